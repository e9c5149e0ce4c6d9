"""What a hostile client on the line network can do (issue 11): one test per row of the
issue's table, each against the real station server (uvicorn, started the way `serve`
starts it, on a free loopback port) with real HTTP requests and a real SQLite file."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import os
import re
import shutil
import socket
import stat
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute

from app.main import create_app
from app.middleware.ids import INT64_MAX
from app.middleware.ratelimit import LoginLimiter, TooManyFailures
from app.server import bound_port, serve_station
from app.settings import AppSettings, station_settings
from station.commands.serve import ensure_admin, first_admin_message
from station.config import ConfigError, load_profile, station_config_from_dict
from station.sim.physics.scenario import ScenarioConfig
from station.store import Database, open_database
from station.store import users as store_users
from station.store.tokens import create_token
from tests.stored_runs import store_simulated_run
from tests.test_api_support import store_light_run
from tests.test_verdict_views import profile_123
from tests.users import PASSWORDS

HUGE = "99999999999999999999"  # > 2**63 - 1


@dataclass
class Live:
    url: str
    db: Database
    app: Any


@contextlib.contextmanager
def live_station(db: Database, db_path: Path, **settings: Any) -> Iterator[Live]:
    """The web station as `serve` runs it (app.server.serve_station: uvicorn, its proxy
    settings), without fixture or IMU, on a free loopback port in a thread."""
    box: dict[str, Any] = {}
    ready = threading.Event()

    def on_ready(server: Any, station: Any) -> None:
        box["port"] = bound_port(server)
        box["app"] = server.config.app
        ready.set()

    def main() -> None:
        loop = asyncio.new_event_loop()
        stop = asyncio.Event()
        box["loop"], box["stop"] = loop, stop

        async def no_station() -> None:
            return None

        try:
            loop.run_until_complete(serve_station(
                AppSettings(db_path=db_path, **settings), db, no_station, port=0,
                on_ready=on_ready, should_exit=stop))
        except BaseException as e:
            box["error"] = e
            ready.set()
        finally:
            loop.close()

    thread = threading.Thread(target=main, name="security-station", daemon=True)
    thread.start()
    assert ready.wait(30) and "error" not in box, box.get("error")
    try:
        yield Live(url=f"http://127.0.0.1:{box['port']}", db=db, app=box["app"])
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        thread.join(30)


@pytest.fixture
def db(users_db) -> Database:
    """The three users' database (tests/conftest.py), copied for each test."""
    return users_db


@pytest.fixture
def db_path(db) -> Path:
    return Path(db.path)


@pytest.fixture
def station(db, db_path) -> Iterator[Live]:
    with live_station(db, db_path) as live:
        yield live


def client(live: Live, **kw: Any) -> httpx.Client:
    return httpx.Client(base_url=live.url, timeout=30, **kw)


def login_form(c: httpx.Client, name: str, password: str, **headers: str) -> httpx.Response:
    c.get("/login")
    return c.post("/login", headers=headers, data={
        "username": name, "password": password, "csrf_token": c.cookies.get("srt_login_csrf"),
    })


@contextlib.contextmanager
def logged_in(live: Live, name: str) -> Iterator[httpx.Client]:
    with client(live) as c:
        r = login_form(c, name, PASSWORDS[name])
        assert r.status_code == 303, r.text
        yield c


def csrf_of(c: httpx.Client, path: str = "/units") -> str:
    m = re.search(r'name="csrf_token" value="([^"]+)"', c.get(path).text)
    assert m, path
    return m.group(1)


def audit(db: Database, action: str) -> list[store_users.AuditEntry]:
    with db.read() as conn:
        return [e for e in store_users.list_audit(conn, limit=1000) if e.action == action]


# -- row 1: anonymous 60 MB multipart POST to /run/confirm ----------------------------


def test_big_anonymous_body_is_refused_before_it_is_read(station, tmp_path, monkeypatch):
    spool = tmp_path / "spool"
    spool.mkdir()
    # The server runs in this process: Starlette's form parser would spool here.
    monkeypatch.setattr(tempfile, "tempdir", str(spool))
    body = os.urandom(1024) * (60 * 1024)  # 60 MiB
    with client(station) as c:
        r = c.post("/run/confirm", files={"serial": ("big.bin", body)})
        assert r.status_code == 413
        assert "accepts at most 64 KiB" in r.text and "60.0 MiB" in r.text

        # Without Content-Length (chunked): counted as it comes, refused past the limit.
        def chunks() -> Iterator[bytes]:
            for _ in range(60):
                yield body[: 1024 * 1024]

        r = c.post("/run/confirm", content=chunks(),
                   headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert r.status_code == 413 and "more than 64 KiB" in r.text
        # The same under /api/: a problem, like every API error.
        r = c.post("/api/v1/runs", content=b"x" * (100 * 1024))
        assert r.status_code == 413
        assert r.headers["content-type"].startswith("application/problem+json")
    assert list(spool.iterdir()) == []
    # The answer comes before the body: 1000 of 60 MiB sent, and the 413 is there.

    host, port = station.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(b"POST /run/confirm HTTP/1.1\r\nHost: x\r\n"
                  b"Content-Type: multipart/form-data; boundary=b\r\n"
                  b"Content-Length: 62914560\r\n\r\n" + b"x" * 1000)
        answer = b""
        while b"\r\n\r\n" not in answer:
            data = s.recv(65536)
            assert data, answer
            answer += data
    assert answer.startswith(b"HTTP/1.1 413 ")
    assert b"connection: close" in answer.lower()


def test_a_profile_may_be_bigger_than_a_form(station):
    body = load_profile().as_dict()
    text = json.dumps(body, indent=2) + " " * (100 * 1024)  # 100 KiB: a big pasted profile
    with logged_in(station, "ada") as c:
        csrf = csrf_of(c)
        r = c.post("/admin/profiles", data={"body": text, "csrf_token": csrf})
        assert r.status_code == 200 and "Saved default version" in r.text
        r = c.post("/admin/tokens", data={"name": "x" * (100 * 1024), "csrf_token": csrf})
        assert r.status_code == 413 and "at most 64 KiB for /admin/tokens" in r.text


# -- row 2: 12 concurrent wrong passwords for one user ---------------------------------


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_concurrent_wrong_passwords_get_only_the_allowed_checks(db, db_path):
    with live_station(db, db_path, password_check_slots=2) as live:
        clients = [client(live) for _ in range(12)]
        for c in clients:
            c.get("/login")
        start = threading.Barrier(12)

        def attempt(c: httpx.Client) -> int:
            start.wait()
            return c.post("/login", data={"username": "olga", "password": "wrong-guess",
                                          "csrf_token": c.cookies.get("srt_login_csrf")}
                          ).status_code

        peak, stop = [0], threading.Event()

        def sample(base: int) -> None:
            while not stop.is_set():
                peak[0] = max(peak[0], _rss() - base)
                time.sleep(0.002)

        sampler = threading.Thread(target=sample, args=(_rss(),))
        sampler.start()
        try:
            with ThreadPoolExecutor(12) as pool:
                statuses = list(pool.map(attempt, clients))
        finally:
            stop.set()
            sampler.join()
            for c in clients:
                c.close()
        gate = live.app.state.password_gate
    # Five failures per name are allowed: five checks, seven refusals at once.
    assert sorted(statuses) == [401] * 5 + [429] * 7
    assert len(audit(db, "login.failed")) == 5
    assert gate.peak_running <= 2
    # argon2id takes 64 MiB per check: two at a time, not five or twelve.
    assert peak[0] < 4 * 64 * 2**20, f"{peak[0] / 2**20:.0f} MiB"


# -- row 3: failed logins with a different X-Forwarded-For each -------------------------


def test_forged_forwarded_for_is_ignored_and_the_peer_audited(db, db_path):
    with live_station(db, db_path, login_max_failures_per_address=8) as live:
        statuses = []
        with client(live) as c:
            for i in range(25):
                r = login_form(c, f"guess{i}", "wrong-guess",
                               **{"X-Forwarded-For": f"203.0.113.{i + 1}",
                                  "Forwarded": f"for=198.51.100.{i + 1}"})
                statuses.append(r.status_code)
    assert statuses == [401] * 8 + [429] * 17
    assert {e.ip for e in audit(db, "login.failed")} == {"127.0.0.1"}


def test_trusted_proxy_names_the_client(db, db_path):
    with live_station(db, db_path, trusted_proxies=("127.0.0.1",),
                      login_max_failures_per_address=2) as live, client(live) as c:
        for i in range(3):  # three clients behind the proxy: each has its own count
            assert login_form(c, f"g{i}", "wrong", **{"X-Forwarded-For":
                                                       f"198.51.100.{i + 1}"}).status_code == 401
        # What the client wrote left of the proxy's entry proves nothing.
        assert login_form(c, "g3", "wrong", **{
            "X-Forwarded-For": "1.1.1.1, 198.51.100.1"}).status_code == 401
        assert login_form(c, "g4", "wrong", **{
            "X-Forwarded-For": "1.1.1.2, 198.51.100.1"}).status_code == 429
        assert login_form(c, "g5", "wrong", **{
            "Forwarded": 'for="[2001:db8::7]:4711";proto=https'}).status_code == 401
        r = login_form(c, "ada", PASSWORDS["ada"], **{"X-Forwarded-For": "198.51.100.9"})
        assert r.status_code == 303
    ips = [e.ip for e in reversed(audit(db, "login.failed"))]
    assert ips == ["198.51.100.1", "198.51.100.2", "198.51.100.3", "198.51.100.1",
                   "2001:db8::7"]
    assert audit(db, "login")[0].ip == "198.51.100.9"


# -- row 4: huge integers in paths and cursors -----------------------------------------


def test_huge_integers_are_404_or_422_never_500(station, db):
    run_id = store_light_run(db, "SN-INT-1")
    _, secret = create_token(db, "mes")
    with logged_in(station, "ada") as c:
        for path in (f"/units/{HUGE}", f"/runs/{HUGE}", f"/units/-{HUGE}",
                     f"/runs/{HUGE}/coefficients.json", f"/admin/profiles/{HUGE}",
                     f"/runs/{run_id}/sequences/s0/{HUGE}/plot", "/units/0"):
            r = c.get(path)
            assert r.status_code == 404, (path, r.status_code)
            assert "There is no page" in r.text
        for path, params in (("/admin/audit", {"before": HUGE}),
                             ("/trends", {"unit_id": HUGE}),
                             ("/compare", {"run": [str(run_id), HUGE]})):
            r = c.get(path, params=params)
            assert r.status_code == 422, (path, r.status_code)
            assert "less than or equal to 9223372036854775807" in r.text
        csrf = csrf_of(c)
        for path in ("/run/resume", "/run/abort"):
            r = c.post(path, data={"run_id": HUGE, "csrf_token": csrf})
            assert r.status_code == 422, path
        r = c.post(f"/admin/tokens/{HUGE}/revoke", data={"csrf_token": csrf})
        assert r.status_code == 404
        assert c.get(f"/runs/{run_id}").status_code == 200  # the connection still serves
    api = {"Authorization": f"Bearer {secret}"}
    with client(station, headers=api) as c:
        for run_id_in_cursor in (10**20, -(10**20), 0):
            raw = json.dumps([1, "desc", "2026-01-01T00:00:00.000Z", run_id_in_cursor])
            cursor = base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")
            r = c.get("/api/v1/runs", params={"cursor": cursor})
            assert r.status_code == 400, r.text
            assert r.headers["content-type"].startswith("application/problem+json")
        r = c.get(f"/api/v1/runs/{HUGE}")
        assert r.status_code == 422 and "problem+json" in r.headers["content-type"]
        assert c.get(f"/api/v1/runs/{run_id}").status_code == 200


def _int_params(route: APIRoute) -> Iterator[tuple[str, Any]]:
    dependant = route.dependant
    stack = [dependant]
    while stack:
        d = stack.pop()
        stack.extend(d.dependencies)
        for field in (*d.path_params, *d.query_params, *d.body_params):
            yield field.name, field


def _api_routes(routes: list[Any]) -> Iterator[APIRoute]:
    for route in routes:
        if isinstance(route, APIRoute):
            yield route
        # An included router (FastAPI keeps it whole since 0.16x), or a mount.
        inner = getattr(route, "original_router", route)
        if inner is not route or not isinstance(route, APIRoute):
            yield from _api_routes(list(getattr(inner, "routes", [])))


def test_every_integer_a_route_takes_is_bounded(tmp_path):
    """By construction: a page added later with a plain `int` id fails here."""
    app = create_app(AppSettings(db_path=tmp_path / "s.db"))
    unbounded, checked = [], []
    routes = list(_api_routes(app.routes))
    assert len(routes) > 30 and any(r.path == "/runs/{run_id}" for r in routes)
    for route in routes:
        for name, field in _int_params(route):
            annotation = str(field.field_info.annotation)
            if "int" not in annotation:
                continue
            text = annotation + repr(field.field_info) + repr(field.field_info.metadata)
            bounded = re.search(r"[Ll]e[=(](\d+)", text)
            checked.append(f"{route.path} {name}")
            if bounded is None or int(bounded.group(1)) > INT64_MAX:
                unbounded.append(f"{route.path} {name}")
    assert unbounded == []
    assert {"/runs/{run_id} run_id", "/run/resume run_id", "/compare run",
            "/runs/{run_id}/certificate run_id", "/runs/{run_id}/certificate.pdf run_id",
            "/admin/audit before", "/runs/{run_id}/recording run_id"} <= set(checked)


# -- row 5: 6 concurrent admin profile saves ------------------------------------------


def test_concurrent_profile_saves_get_consecutive_versions(station, db):
    with logged_in(station, "ada") as admin:
        csrf = csrf_of(admin, "/admin/profiles")
        cookies = dict(admin.cookies)
    bodies = []
    for i in range(6):
        body = load_profile().as_dict()
        body["limits"]["groups"]["gyro_scale"]["max_abs"] = 4000 + i
        bodies.append(json.dumps(body))
    start = threading.Barrier(6)

    def save(body: str) -> httpx.Response:
        with client(station, cookies=cookies) as c:
            start.wait()
            return c.post("/admin/profiles", data={"body": body, "csrf_token": csrf})

    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(save, bodies))
    assert [r.status_code for r in answers] == [200] * 6, [r.text[-300:] for r in answers]
    rows = db.query("SELECT version, body FROM limits_versions WHERE profile_name = 'default'"
                    " ORDER BY version")
    versions = [r["version"] for r in rows]
    assert versions == list(range(versions[0], versions[0] + 6))
    limits = sorted(json.loads(r["body"])["limits"]["groups"]["gyro_scale"]["max_abs"]
                    for r in rows)
    assert limits == [4000 + i for i in range(6)]
    assert len(audit(db, "profile.change")) == 6


# -- row 6: re-process with tolerance=inf ---------------------------------------------


def test_reprocess_options_are_checked_before_any_work(station, db):
    run_id = store_light_run(db, "SN-RE-1")  # no raw data: any work would answer 404
    with logged_in(station, "erik") as c:
        csrf = csrf_of(c)
        for fields, message in (
            ({"tolerance": "inf"}, "Tolerance must be a number above 0"),
            ({"tolerance": "1e400"}, "Tolerance must be a number above 0"),
            ({"tolerance": "-Infinity"}, "tolerance"),
            ({"tolerance": "nan"}, "tolerance"),
            ({"tolerance": "5000"}, "at most 1000"),
            ({"iterations": "0"}, "iterations"),
            ({"iterations": HUGE}, "iterations"),
        ):
            r = c.post(f"/runs/{run_id}/reprocess", data={"csrf_token": csrf, **fields})
            assert r.status_code == 422, (fields, r.status_code)
            assert message in r.text, fields
        r = c.post(f"/runs/{run_id}/reprocess", data={"csrf_token": csrf, "tolerance": "0.5"})
        assert r.status_code == 404  # the check passed, the work found no raw data
    assert audit(db, "run.reprocess") == []


def test_a_failed_reprocess_is_audited_with_its_reason(station, db, tmp_path):
    cfg = ScenarioConfig(sequences=("1", "2", "3"), sample_rate_hz=100.0, window_s=4.0,
                         noise=False, serial="SN-RE-2")
    run_id = store_simulated_run(db, cfg, profile=load_profile(profile_123(tmp_path)))
    # The run's stored profile is damaged: the work must stop with a reason, and say so.
    with db.write() as conn:
        conn.execute("UPDATE runs SET profile = ? WHERE id = ?",
                     (json.dumps({"sequences": {"order": ["no-such-sequence"]}}), run_id))
    with logged_in(station, "erik") as c:
        r = c.post(f"/runs/{run_id}/reprocess",
                   data={"csrf_token": csrf_of(c), "tolerance": "0.5"})
    assert r.status_code == 409, r.text
    assert audit(db, "run.reprocess") == []
    [entry] = audit(db, "run.reprocess.failed")
    assert entry.username == "erik" and entry.target == f"run:{run_id}"
    assert "profile" in entry.detail["error"] and entry.detail["tolerance"] == 0.5


# -- row 7: database path containing '#' or '?' --------------------------------------


def test_database_path_with_uri_characters_works(tmp_path, users_template):
    parent = tmp_path / "line#2?bay=3%20"
    parent.mkdir()
    path = parent / "station#1?.db"
    shutil.copyfile(users_template, path)
    with open_database(path) as database, live_station(database, path) as live, \
            logged_in(live, "ada") as c:
        assert c.get("/admin/users").status_code == 200
        assert "olga" in c.get("/admin/users").text
    assert sorted(p.name for p in tmp_path.iterdir()) == [parent.name]
    assert {p.name for p in parent.iterdir()} <= {path.name, path.name + "-wal",
                                                  path.name + "-shm"}


# -- row 8: unknown path under /api/ --------------------------------------------------


def test_api_errors_are_always_problems(station, db):
    _, secret = create_token(db, "mes")
    with client(station, headers={"Authorization": f"Bearer {secret}"}) as c:
        for method, path, status in (("GET", "/api/v1/nothing", 404), ("GET", "/api/x", 404),
                                     ("POST", "/api/v1/runs", 405),
                                     ("DELETE", "/api/v1/runs/1", 405),
                                     ("GET", "/api/v1/runs/abc", 422)):
            r = c.request(method, path)
            assert r.status_code == status, (method, path)
            assert r.headers["content-type"].startswith("application/problem+json")
            body = r.json()
            assert body["status"] == status and body["detail"] and body["type"]
        assert "GET" in c.post("/api/v1/runs").headers["allow"]
    with client(station) as c:  # no token
        r = c.get("/api/v1/runs")
        assert r.status_code == 401 and "problem+json" in r.headers["content-type"]


# -- row 9: the page showing a new API token's secret ---------------------------------


def test_pages_are_not_cacheable(station):
    with logged_in(station, "ada") as c:
        r = c.post("/admin/tokens", data={"name": "mes-1", "csrf_token": csrf_of(c)})
        assert r.status_code == 200 and "srt_" in r.text
        assert r.headers["cache-control"] == "no-store"
        for path in ("/", "/units", "/admin/users", "/admin/audit", "/no-such-page",
                     "/login"):
            assert c.get(path).headers["cache-control"] == "no-store", path
        assert "no-store" not in c.get("/static/station.css").headers.get("cache-control", "")


# -- row 10: error pages ---------------------------------------------------------------


def test_error_pages_show_a_reference_not_internals(station, db, caplog):
    run_id = store_light_run(db, "SN-ERR-1")
    _, secret = create_token(db, "mes")
    with db.write() as conn:
        conn.execute("DROP TABLE sequence_results")  # what a damaged database looks like
    caplog.set_level(logging.ERROR, logger="app.middleware.incident")
    with logged_in(station, "erik") as c:
        r = c.get(f"/runs/{run_id}")
    assert r.status_code == 500
    ref = re.search(r"reference (E-[0-9A-F]{8})", r.text)
    assert ref, r.text
    for leak in ("OperationalError", "sequence_results", "no such table", "Traceback"):
        assert leak not in r.text
    assert r.headers["cache-control"] == "no-store" and "content-security-policy" in r.headers
    with client(station, headers={"Authorization": f"Bearer {secret}"}) as c:
        r = c.get(f"/api/v1/runs/{run_id}")
    assert r.status_code == 500 and "problem+json" in r.headers["content-type"]
    api_ref = re.search(r"reference (E-[0-9A-F]{8})", r.json()["detail"])
    assert api_ref and "OperationalError" not in r.text and "sequence_results" not in r.text
    # The detail is in the log, under the reference.
    logged = {rec.getMessage(): rec for rec in caplog.records}
    for reference in (ref.group(1), api_ref.group(1)):
        record = next(rec for msg, rec in logged.items() if reference in msg)
        assert record.exc_info and "no such table" in str(record.exc_info[1])


# -- row 11: `serve` with SRT_ADMIN_PASSWORD set -------------------------------------
# (the whole `serve --sim` run with it set: tests/test_web_cli.py)


def test_admin_password_is_printed_only_when_generated(tmp_path, monkeypatch):
    monkeypatch.setenv("SRT_ADMIN_PASSWORD", "chosen-by-me-1")
    with open_database(tmp_path / "a.db") as d:
        name, password = ensure_admin(d)
        assert password is None
        assert "chosen-by-me-1" not in first_admin_message(name, password)
        assert "$SRT_ADMIN_PASSWORD" in first_admin_message(name, password)
        with d.read() as conn:
            assert store_users.authenticate(conn, name, "chosen-by-me-1") is not None
    monkeypatch.delenv("SRT_ADMIN_PASSWORD")
    with open_database(tmp_path / "b.db") as d:
        name, password = ensure_admin(d)
        assert password and repr(password) in first_admin_message(name, password)
        with d.read() as conn:
            assert store_users.authenticate(conn, name, password) is not None
        assert ensure_admin(d) is None  # once


# -- row 12: database files world-readable ----------------------------------------------


def test_database_files_are_created_private(tmp_path, users_template):
    old = os.umask(0o022)
    try:
        path = tmp_path / "new" / "station.db"
        path.parent.mkdir()
        with open_database(path) as database, live_station(database, path) as live:
            with database.write() as conn:
                store_users.create_user(conn, "ada", "admin", PASSWORDS["ada"])
            with logged_in(live, "ada") as c:
                assert c.get("/admin/audit").status_code == 200
            files = {p.name: stat.S_IMODE(p.stat().st_mode) for p in path.parent.iterdir()}
        assert set(files) >= {"station.db", "station.db-wal", "station.db-shm"}
        assert set(files.values()) == {0o600}, {k: oct(v) for k, v in files.items()}
        # A database an older version left world-readable is tightened when opened.
        legacy = tmp_path / "legacy.db"
        shutil.copyfile(users_template, legacy)
        legacy.chmod(0o644)
        open_database(legacy).close()
        assert stat.S_IMODE(legacy.stat().st_mode) == 0o600
    finally:
        os.umask(old)


# -- row 13: a station on a network address, behind TLS --------------------------------


def test_behind_tls_sends_secure_cookies_and_hsts(db, db_path):
    with live_station(db, db_path, behind_tls=True, cookie_secure=True,
                      trusted_proxies=("127.0.0.1",)) as live, client(live) as c:
        r = c.get("/login")
        assert "Secure" in r.headers["set-cookie"]
        assert r.headers["strict-transport-security"] == "max-age=31536000"
        # httpx keeps Secure cookies to https: hand the login cookie back by hand.
        token = r.headers["set-cookie"].split(";")[0].split("=", 1)[1]
        r = c.post("/login", headers={"Cookie": f"srt_login_csrf={token}"},
                   data={"username": "ada", "password": PASSWORDS["ada"], "csrf_token": token})
        assert r.status_code == 303
        session = next(v for k, v in r.headers.multi_items()
                       if k == "set-cookie" and v.startswith("srt_session="))
        assert "Secure" in session and "HttpOnly" in session
    with live_station(db, db_path) as live, client(live) as c:
        r = c.get("/login")
        assert "strict-transport-security" not in r.headers
        assert "Secure" not in r.headers["set-cookie"]


def _config(web: dict[str, Any]) -> dict[str, Any]:
    return {"station": {"name": "bay-1"}, "site": {"latitude_deg": 45.0},
            "imu": {"port": "/dev/ttyUSB0"}, "fixture": {"host": "10.0.0.7"}, "web": web}


def test_web_config_keys(tmp_path):
    c = station_config_from_dict(_config({"host": "10.0.0.5", "behind_tls": True,
                                          "trusted_proxies": ["127.0.0.1", "10.0.0.0/24"]}))
    assert c.web_behind_tls and c.web_secure_cookies  # Secure cookies follow TLS by default
    s = station_settings(tmp_path / "s.db", "bay-1", c)
    assert s.behind_tls and s.cookie_secure and s.trusted_proxies == ("127.0.0.1",
                                                                      "10.0.0.0/24")
    plain = station_config_from_dict(_config({}))
    assert not plain.web_behind_tls and not plain.web_secure_cookies
    assert plain.web_trusted_proxies == ()
    for web, message in (
        ({"behind_tls": True}, "needs 'web.trusted_proxies'"),
        ({"trusted_proxies": ["proxy.local"]}, "'proxy.local' is not an IP address"),
        ({"trusted_proxies": "127.0.0.1"}, "must be an array"),
        ({"secure_cookies": "yes"}, "must be true or false"),
    ):
        with pytest.raises(ConfigError, match=re.escape(message)):
            station_config_from_dict(_config(web))
    with pytest.raises(ValueError, match="not an IP address"):
        AppSettings(db_path=tmp_path / "s.db", trusted_proxies=("nonsense",))


# -- the login limiter's memory ---------------------------------------------------------


def test_login_limiter_memory_is_bounded_and_expires():
    now = [1000.0]
    limiter = LoginLimiter({"user": 5, "ip": 20}, 300.0, max_keys=100, clock=lambda: now[0])
    for i in range(5000):  # a guesser with many names and addresses
        limiter.begin(user=f"name-{i}", ip=f"10.0.{i // 250}.{i % 250}").failed()
    assert len(limiter) == 100
    # The newest keys are the ones kept, with their counts.
    for _ in range(4):
        limiter.begin(user="name-4999", ip="192.0.2.1").failed()
    with pytest.raises(TooManyFailures):
        limiter.begin(user="name-4999", ip="192.0.2.2")
    now[0] += 301.0  # the window passes: every key expires
    limiter.begin(user="name-4999", ip="192.0.2.2").succeeded()
    assert len(limiter) == 0  # a success leaves no slot behind
    assert limiter.retry_after(user="name-4999", ip="192.0.2.2") == 0


def test_a_pending_check_holds_its_slot():
    limiter = LoginLimiter({"user": 2, "ip": 20}, 300.0)
    first = limiter.begin(user="olga", ip="a")
    limiter.begin(user="olga", ip="b")  # two checks under way: no third
    with pytest.raises(TooManyFailures):
        limiter.begin(user="olga", ip="c")
    first.succeeded()  # a success frees its slot and forgets the name's failures
    limiter.begin(user="olga", ip="c").failed()
    with pytest.raises(TooManyFailures):
        limiter.begin(user="olga", ip="d")
