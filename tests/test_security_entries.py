"""Issue 22, the station's half: one serial rule at every entry, downloads named safely
for any stored value, live streams that end with their session, slow clients dropped.

Against real servers on loopback (tests/test_security.py's `live_station`, the simulated
station of tests/web_live.py, `srt-station fleet serve` on the suite's PostgreSQL) with
real HTTP, raw sockets where the client must misbehave, and real SQLite files.
"""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import quote, unquote

import httpx
import pytest

from app.middleware.downloads import attachment
from station import cli
from station.serials import SERIAL_RULE, serial_problem
from station.sim.physics.scenario import ScenarioConfig
from station.store import Database, open_database
from station.store import users as store_users
from station.store.tokens import create_token
from tests.fleet_support import FleetProcess
from tests.pgcluster import free_port
from tests.stored_runs import store_simulated_run
from tests.test_security import Live, csrf_of, live_station, logged_in
from tests.test_verdict_views import profile_123
from tests.users import PASSWORDS
from tests.web_live import LiveStation, start_live_station

#: What `calibrate --serial` used to accept: non-ASCII, a header parameter, a header line.
ODD = ("ÜNIT-ñ-测试", 'x"; filename="evil.exe', "SN-1\r\nX-Evil: 1")
#: More that the rule refuses: lower case, too short, too long, a leading dash.
ALSO_ODD = ("sn-0001", "AB", "A" * 33, "-SN-1", "SN 1")


def test_the_rule_keeps_what_labels_carry_and_names_itself():
    for good in ("SN-0001", "ABC", "A" * 32, "0-1-2"):
        assert serial_problem(good) is None, good
    for bad in ODD + ALSO_ODD:
        problem = serial_problem(bad)
        assert problem is not None and SERIAL_RULE in problem, bad
        assert "\r" not in problem and "\n" not in problem  # quoted safely in messages
    assert "empty" in (serial_problem("") or "")


# -- the serial rule at every entry --------------------------------------------------


@pytest.fixture
def station(users_db) -> Iterator[Live]:
    with live_station(users_db, Path(users_db.path)) as live:
        yield live


@pytest.fixture(scope="module")
def sim_station(tmp_path_factory, users_template) -> Iterator[LiveStation]:
    path = tmp_path_factory.mktemp("streams") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    with db.write() as conn:
        for name in ("sse-logout", "sse-disabled", "sse-password", "sse-expired"):
            store_users.create_user(conn, name, "operator", "stream-pw-1")
    station = start_live_station(db, path)
    yield station
    station.close()
    db.close()
    assert not station.errors, station.errors


def _units(db: Database) -> list[str]:
    with db.read() as conn:
        return [r[0] for r in conn.execute("SELECT serial FROM units")]


def test_odd_serials_are_refused_by_the_panel(sim_station):
    with logged_in(sim_station, "olga") as c:  # type: ignore[arg-type]
        csrf = csrf_of(c, "/")
        for serial in ODD + ALSO_ODD:
            for route in ("/run/confirm", "/run/start"):
                r = c.post(route, data={"serial": serial, "csrf_token": csrf})
                assert r.status_code == 422, (route, serial, r.status_code)
                assert "is not a valid serial number" in r.text
                assert "3 to 32 capital letters" in r.text
        r = c.post("/run/confirm", data={"serial": "SN-0001", "csrf_token": csrf})
        assert r.status_code == 200 and "SN-0001" in r.text
    assert _units(sim_station.db) == []


def test_odd_serials_are_refused_by_the_api(station):
    _, secret = create_token(station.db, "mes")
    with httpx.Client(base_url=station.url, timeout=30,
                      headers={"Authorization": f"Bearer {secret}"}) as c:
        for serial in ODD + ALSO_ODD:
            for r in (c.get("/api/v1/runs", params={"serial": serial}),
                      c.get(f"/api/v1/units/{quote(serial, safe='')}"),
                      c.get(f"/api/v1/units/{quote(serial, safe='')}/repeatability",
                            params={"runs": "1,2"})):
                assert r.status_code == 422, (r.url, r.status_code, r.text)
                assert r.headers["content-type"].startswith("application/problem+json")
                assert SERIAL_RULE in r.json()["detail"], r.json()
        assert c.get("/api/v1/runs", params={"serial": "SN-0001"}).status_code == 200
        assert c.get("/api/v1/units/SN-0001").status_code == 404  # well-formed, unknown


def test_odd_serials_are_refused_by_the_cli(tmp_path, capsys):
    db_path = tmp_path / "station.db"
    for serial in ODD + ALSO_ODD:
        code = cli.main(["calibrate", "--sim", f"--serial={serial}", "--db", str(db_path)])
        err = capsys.readouterr().err
        assert code == 2, err
        assert "srt-station calibrate: --serial:" in err and SERIAL_RULE in err, err
    # One per slot: the slot is named.
    code = cli.main(["calibrate", "--sim", "--slots", "2", "--serial", "SN-0001,sn-2",
                     "--db", str(db_path)])
    err = capsys.readouterr().err
    assert code == 2 and "--serial (slot 2):" in err and "“sn-2”" in err, err
    code = cli.main(["simulate", "--serial", ODD[1], "--out", str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert code == 2 and "srt-station simulate: --serial:" in err, err
    assert not (tmp_path / "x.npz").exists()
    db = open_database(db_path)
    try:
        assert _units(db) == []
    finally:
        db.close()


def test_odd_serials_are_refused_by_the_fleet_ingest():
    from fleet.ingest import IngestError, parse_push

    for serial in ODD + ALSO_ODD:
        with pytest.raises(IngestError, match="record field 'serial'") as e:
            parse_push(json.dumps({"id": 7, "serial": serial}).encode())
        assert SERIAL_RULE in str(e.value)
    with pytest.raises(IngestError) as e:  # well-formed: the next field is the problem
        parse_push(json.dumps({"id": 7, "serial": "SN-0001"}).encode())
    assert "serial" not in str(e.value)


# -- downloads of values stored before the rule --------------------------------------


#: The one form of the header: an ASCII quoted `filename` that nothing can end early, and
#: optionally `filename*` (RFC 5987: UTF-8, percent-encoded).
_DISPOSITION = re.compile(
    r'attachment; filename="(?P<plain>[A-Za-z0-9._+-]+)"'
    r"(?:; filename\*=UTF-8''(?P<star>[A-Za-z0-9%._~-]+))?")


def _filename(header: str) -> tuple[str, str | None]:
    """(filename, decoded filename* or None) of a Content-Disposition value; fails on
    anything but one attachment with one name and at most one encoded name."""
    m = _DISPOSITION.fullmatch(header)
    assert m, header
    star = m["star"]
    return m["plain"], None if star is None else unquote(star, encoding="utf-8",
                                                         errors="strict")


def test_content_disposition_of_any_name():
    assert attachment("SN-0001-run7.npz") == {
        "Content-Disposition": 'attachment; filename="SN-0001-run7.npz"'}
    for name in ("ÜNIT-ñ-测试-run7.npz", 'x"; filename="evil.exe-run7.npz', "a\r\nb;c\\d/e",
                 "\x00"):
        plain, star = _filename(attachment(name)["Content-Disposition"])
        assert star == name and plain.isascii()


@pytest.fixture(scope="module")
def odd_station(tmp_path_factory, users_template) -> Iterator[tuple[Live, int]]:
    """A station with one solved run with raw data (three sequences, 100 Hz): its unit's
    serial is then set to each odd value in the database, as one written before the rule."""
    tmp = tmp_path_factory.mktemp("odd")
    path = tmp / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    cfg = ScenarioConfig(sequences=("1", "2", "3"), sample_rate_hz=100.0, window_s=4.0,
                         noise=False, serial="SN-ODD")
    from station.config import load_profile

    run_id = store_simulated_run(db, cfg, profile=load_profile(profile_123(tmp)))
    try:
        with live_station(db, path) as live:
            yield live, run_id
    finally:
        db.close()


def _set_serial(db: Database, serial: str) -> None:
    with db.write() as conn:  # what a database from before the rule may hold
        conn.execute("UPDATE units SET serial = ?", (serial,))


def test_downloads_of_stored_odd_serials_are_well_formed(odd_station):
    live, run_id = odd_station
    _, secret = create_token(live.db, "mes")
    with logged_in(live, "erik") as c:
        for serial in ODD:
            _set_serial(live.db, serial)
            for path, suffix in ((f"/runs/{run_id}/recording.npz", f"-run{run_id}.npz"),
                                 (f"/runs/{run_id}/coefficients.json",
                                  f"-run{run_id}-coefficients.json")):
                r = c.get(path)
                assert r.status_code == 200, (serial, path, r.status_code, r.text[:300])
                plain, star = _filename(r.headers["content-disposition"])
                assert star == serial + suffix, (plain, star)
                assert "evil.exe" not in plain or plain.startswith("x__")
            body = json.loads(c.get(f"/runs/{run_id}/coefficients.json").content)
            assert body["serial"] == serial
            # The unit page opens, from the link the run's page gives.
            r = c.get(f"/units/{quote(serial, safe='')}")
            assert r.status_code == 200, (serial, r.status_code)
            assert f'/runs/{run_id}"' in r.text
    # The certificate (here from the API, which the fleet serves too): the non-ASCII
    # serial, once a 500 (latin-1 encoding of the header).
    _set_serial(live.db, ODD[0])
    r = httpx.get(f"{live.url}/api/v1/runs/{run_id}/certificate", timeout=60,
                  headers={"Authorization": f"Bearer {secret}"})
    if r.status_code == 503:
        pytest.skip(f"no PDF on this machine: {r.text[:200]}")
    assert r.status_code == 200, (r.status_code, r.text[:300])
    _, star = _filename(r.headers["content-disposition"])
    assert star == f"{ODD[0]}-run{run_id}-certificate.pdf"


# -- live streams end with their session ---------------------------------------------


@contextlib.contextmanager
def _open_stream(url: str, cookies: httpx.Cookies) -> Iterator[tuple[threading.Event, list]]:
    """/run/events read in a thread: (set when the stream has ended, its lines)."""
    opened, ended, lines = threading.Event(), threading.Event(), []

    def read() -> None:
        with httpx.Client(base_url=url, cookies=cookies, timeout=30) as s, \
                s.stream("GET", "/run/events") as r:
            assert r.status_code == 200
            opened.set()
            for line in r.iter_lines():
                lines.append(line)
        ended.set()

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    assert opened.wait(10), "the stream did not open"
    yield ended, lines
    thread.join(10)


def _user_id(db: Database, name: str) -> int:
    with db.read() as conn:
        user = store_users.get_user_by_name(conn, name)
    assert user is not None
    return user.id


def _stream_end_after(live: LiveStation, name: str,
                      end: Callable[[httpx.Client], None], *, hold: float = 0.0) -> float:
    """Seconds from `end(client of name's session)` returning to the stream's end."""
    with httpx.Client(base_url=live.url, timeout=30) as c:
        c.get("/login")
        r = c.post("/login", data={"username": name, "password": PASSWORDS.get(
            name, "stream-pw-1"), "csrf_token": c.cookies.get("srt_login_csrf")})
        assert r.status_code == 303, r.text
        with _open_stream(live.url, c.cookies) as (ended, lines):
            if hold:
                assert not ended.wait(hold), "the stream ended while its session holds"
            end(c)
            t0 = time.monotonic()
            assert ended.wait(10), "the stream did not end"
            elapsed = time.monotonic() - t0
        assert "event: end" in lines, lines
    return elapsed


def _admin(live: LiveStation, path: str, data: dict[str, str]) -> None:
    with httpx.Client(base_url=live.url, timeout=30) as a:
        a.get("/login")
        a.post("/login", data={"username": "ada", "password": PASSWORDS["ada"],
                               "csrf_token": a.cookies.get("srt_login_csrf")})
        r = a.post(path, data={**data, "csrf_token": csrf_of(a, "/admin/users")})
        assert r.status_code in (200, 303), r.text


def test_stream_ends_within_a_second_of_logout(sim_station):
    def logout(c: httpx.Client) -> None:
        r = c.post("/logout", data={"csrf_token": csrf_of(c, "/")})
        assert r.status_code == 303

    # Open for longer than two session checks while the session holds, then ended.
    assert _stream_end_after(sim_station, "sse-logout", logout, hold=1.2) < 1.0


def test_stream_ends_within_a_second_of_the_user_being_disabled(sim_station):
    uid = _user_id(sim_station.db, "sse-disabled")
    elapsed = _stream_end_after(sim_station, "sse-disabled", lambda c: _admin(
        sim_station, f"/admin/users/{uid}/disabled", {"disabled": "true"}))
    assert elapsed < 1.0


def test_stream_ends_within_a_second_of_a_password_change(sim_station):
    uid = _user_id(sim_station.db, "sse-password")
    elapsed = _stream_end_after(sim_station, "sse-password", lambda c: _admin(
        sim_station, f"/admin/users/{uid}/password", {"password": "another-pw-22"}))
    assert elapsed < 1.0


def test_stream_ends_within_a_second_of_the_session_expiring(sim_station):
    def expire(c: httpx.Client) -> None:
        with sim_station.db.write() as conn:
            conn.execute("UPDATE sessions SET expires_at = '2000-01-01T00:00:00Z' "
                         "WHERE user_id = ?", (_user_id(sim_station.db, "sse-expired"),))

    assert _stream_end_after(sim_station, "sse-expired", expire) < 1.0


# -- slow clients time out -----------------------------------------------------------

TIMEOUT_S = 1.0


def _dropped_after(address: tuple[str, int], first: bytes, drip: bytes) -> tuple[float, bytes]:
    """Send `first`, then `drip` every 0.2 s; (seconds until the server closed, what it
    answered)."""
    with socket.create_connection(address, timeout=10) as s:
        t0 = time.monotonic()
        if first:
            s.sendall(first)
        s.settimeout(0.2)
        answer = b""
        while time.monotonic() - t0 < 10:
            try:
                data = s.recv(65536)
            except TimeoutError:
                with contextlib.suppress(OSError):
                    s.sendall(drip)
                continue
            except ConnectionResetError:
                break
            if not data:
                break
            answer += data
        return time.monotonic() - t0, answer


def _address(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def _check_slow_clients(url: str) -> None:
    address = _address(url)
    # Headers one line at a time, never ending: 408, then closed.
    elapsed, answer = _dropped_after(address, b"GET /login HTTP/1.1\r\nHost: x\r\n",
                                     b"X-Slow: 1\r\n")
    assert TIMEOUT_S * 0.9 <= elapsed < TIMEOUT_S + 1.5, elapsed
    assert answer.startswith(b"HTTP/1.1 408 "), answer
    # A connection that never sends a byte.
    elapsed, answer = _dropped_after(address, b"", b"")
    assert TIMEOUT_S * 0.9 <= elapsed < TIMEOUT_S + 1.5 and answer.startswith(b"HTTP/1.1 408")
    # A body that never ends: closed.
    elapsed, _ = _dropped_after(address, b"POST /login HTTP/1.1\r\nHost: x\r\n"
                                b"Content-Type: application/x-www-form-urlencoded\r\n"
                                b"Content-Length: 1000\r\n\r\nusername=", b"a")
    assert TIMEOUT_S * 0.9 <= elapsed < TIMEOUT_S + 1.5, elapsed
    # A kept-alive connection's next request gets the same bound; the first one is served.
    elapsed, answer = _dropped_after(address, b"GET /login HTTP/1.1\r\nHost: x\r\n\r\n"
                                     b"GET /login HTTP/1.1\r\n", b"X-Slow: 1\r\n")
    assert answer.startswith(b"HTTP/1.1 200 ") and b"HTTP/1.1 408 " in answer, answer[:200]
    assert elapsed < 2 * TIMEOUT_S + 1.5, elapsed


def test_slow_clients_are_dropped_by_the_station(users_db):
    with live_station(users_db, Path(users_db.path), request_timeout_s=TIMEOUT_S) as live:
        _check_slow_clients(live.url)
        # A request that takes its time below the bound is served.
        with logged_in(live, "olga") as c:
            assert c.get("/").status_code == 200


def test_slow_clients_are_dropped_by_the_fleet(fleet_url):
    with FleetProcess(fleet_url, free_port(), "--request-timeout", str(TIMEOUT_S)) as fleet:
        _check_slow_clients(fleet.url)
        assert httpx.get(fleet.url + "/healthz", timeout=10).status_code == 200


def test_request_timeout_is_a_web_key(tmp_path):
    from station.config import ConfigError, station_config_from_dict
    from tests.test_security import _config

    cfg = station_config_from_dict(_config({"request_timeout_s": 5}), tmp_path / "s.toml")
    assert cfg.web_request_timeout_s == 5.0
    with pytest.raises(ConfigError, match="request_timeout_s"):
        station_config_from_dict(_config({"request_timeout_s": 0}), tmp_path / "s.toml")
    assert station_config_from_dict(_config({}), tmp_path / "s.toml").web_request_timeout_s == 30
