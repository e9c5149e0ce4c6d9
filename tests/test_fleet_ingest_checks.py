"""What a push may not do to the fleet (issue 22), against `srt-station fleet serve` on the
suite's PostgreSQL cluster: poisoned times are refused and a damaged row never fails a
read; a refused push writes nothing; a malformed push is a 4xx problem and the server
stays up; an Idempotency-Key names one run."""

from __future__ import annotations

import json
import subprocess
from typing import Any

import httpx
import psycopg
import pytest

from tests.fleet_support import CLI, T0, FleetProcess, create_token, record
from tests.pgcluster import free_port
from tests.users import PASSWORDS

pytestmark = pytest.mark.timeout(120)

PROBLEM = "application/problem+json"


def _push(url: str, token: str, rec: dict | None = None, *, text: str | None = None,
          key: str | None = None, files: list | None = None,
          data: dict | None = None) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token}"}
    if key is not None:
        headers["Idempotency-Key"] = key
    body = text.encode("utf-8", "surrogatepass") if text is not None else (
        json.dumps(rec).encode())
    return httpx.post(url + "/ingest/v1/runs", headers=headers, data=data,
                      files=files or [("record", ("record.json", body, "application/json"))],
                      timeout=60)


def _dump(url: str, *tables: str) -> dict[str, list[str]]:
    """Each table's rows as JSON text in id order: a byte-for-byte picture of them."""
    with psycopg.connect(url) as conn:
        return {t: [r[0] for r in conn.execute(
            f"SELECT row_to_json(x)::text FROM {t} x ORDER BY 1")] for t in tables}


def _refused(r: httpx.Response, status: int, kind: str, words: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    body = r.json()
    assert body["type"].rsplit("/", 1)[-1] == kind and words in body["detail"], body
    return body


def test_poisoned_times_are_refused_and_a_damaged_row_never_fails_a_read(fleet_url):
    push = create_token(fleet_url, "line-1", "push")
    reader = create_token(fleet_url, "mes", "read")
    p = subprocess.run([*CLI, "fleet", "user", "create", "erik", "--role", "engineer",
                        "--database", fleet_url], input=PASSWORDS["erik"] + "\n",
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    with FleetProcess(fleet_url, free_port()) as fleet:
        assert _push(fleet.url, push, record(1, "SN-1", "line-1", T0)).status_code == 201
        # The offsets real zones have, at their ends, are a plausible time.
        east = {**record(2, "SN-1", "line-1", T0), "started_at": "2026-03-02T22:00:00+14:00"}
        assert _push(fleet.url, push, east).status_code == 201
        for field, value, words in [
            ("started_at", "9999-12-31T23:59:59-23:59", "no time zone has"),
            ("ended_at", "9999-12-31T23:59:59-23:59", "no time zone has"),
            ("started_at", "0001-01-01T00:00:00+14:00", "in the years 2000 to 2099"),
            ("ended_at", "9999-12-31T23:59:59+00:00", "in the years 2000 to 2099"),
            ("started_at", "2026-03-02T08:00:00+15:00", "no time zone has"),
            ("started_at", "2026-03-02T08:00:00", "time zone"),
        ]:
            rec = {**record(3, "SN-3", "line-1", T0), field: value}
            _refused(_push(fleet.url, push, rec), 422, "invalid-push", words)
        # A row that got in by hand, as the one push did before: its times beyond what any
        # reader converts, its trend day too.
        with psycopg.connect(fleet_url, autocommit=True) as conn:
            bad = conn.execute(
                "INSERT INTO runs (station_id, station_run_id, unit_id, model, status, "
                "outcome, operator, started_at, ended_at, profile_name, software_version, "
                "record_version, passed, record, record_sha256) SELECT station_id, 99, "
                "unit_id, model, status, outcome, operator, "
                "'10000-01-01 23:58:59+00', 'infinity', profile_name, software_version, "
                "record_version, passed, record, record_sha256 FROM runs "
                "WHERE station_run_id = 1 RETURNING id").fetchone()[0]
            conn.execute("INSERT INTO trend_daily (param, source, day, station_id, model, n, "
                         "sum, sumsq, min, max, n_sigma, sum_sigma) VALUES ('kxx', 0, "
                         "'10000-01-01', 1, 'IMU-A', 1, 1, 1, 1, 1, 0, 0)")
        headers = {"Authorization": f"Bearer {reader}"}
        with httpx.Client(base_url=fleet.url, headers=headers, timeout=30) as c:
            for params in ({}, {"since": "2000-01-01T00:00:00Z"}, {"station": "line-1"},
                           {"serial": "SN-1"}, {"limit": 1}):
                r = c.get("/api/v1/runs", params=params)
                assert r.status_code == 200, (params, r.text)
                assert bad not in [x["id"] for x in r.json()["runs"]]
            # Paging past where the damaged row sorts: every good run, once.
            seen, cursor = [], None
            while True:
                page = c.get("/api/v1/runs", params={"limit": 1, **(
                    {"cursor": cursor} if cursor else {})}).json()
                seen += [x["station_run_id"] for x in page["runs"]]
                if not (cursor := page["next_cursor"]):
                    break
            assert sorted(seen) == [1, 2]
            unit = c.get("/api/v1/units/SN-1")
            assert unit.status_code == 200 and len(unit.json()["runs"]) == 2
            shown = c.get(f"/api/v1/runs/{bad}")
            assert shown.status_code == 200  # the record as pushed; the row's times unread
            trend = c.get("/api/v1/trends", params={"param": "kxx", "bucket": "day"})
            assert trend.status_code == 200 and trend.json()["n_runs"] == 2
            # The poisoned times as filters: an answer, or a 422 that says why.
            for path, params in [
                ("/api/v1/runs", {"since": "9999-12-31T23:59:59-23:59"}),
                ("/api/v1/runs", {"until": "0001-01-01T00:00:00+14:00"}),
                ("/api/v1/trends", {"param": "kxx", "since": "0001-01-01T00:00:00+14:00"}),
                ("/api/v1/trends", {"param": "kxx", "until": "9999-12-31T23:59:59-23:59"}),
                ("/api/v1/trends", {"param": "kxx", "since": "2026-01-01T00:00:00+15:00"}),
            ]:
                r = c.get(path, params=params)
                assert r.status_code in (200, 422), (path, params, r.text)
        with httpx.Client(base_url=fleet.url, timeout=30) as c:
            c.get("/login")
            assert c.post("/login", data={"username": "erik", "password": PASSWORDS["erik"],
                                          "csrf_token": c.cookies.get("srt_login_csrf"),
                                          "next": "/"}).status_code == 303
            for page in ("/units/SN-1", "/trends?param=kxx&bucket=day", "/"):
                assert c.get(page).status_code == 200, page
        fleet.log.seek(0)
        log = fleet.log.read()
    assert f"run(s) {bad} have a started_at no reader can convert" in log, log
    assert "cannot be read" in log


def test_a_refused_push_writes_nothing(fleet_url):
    tokens = {s: create_token(fleet_url, s, "push") for s in ("line-1", "line-2")}
    with FleetProcess(fleet_url, free_port()) as fleet:
        url = fleet.url
        first = record(1, "SN-1", "line-1", T0, model="IMU-A")
        assert _push(url, tokens["line-1"], first, key="run-1-a").status_code == 201
        assert _push(url, tokens["line-2"], {**record(7, "SN-NOMODEL", "line-2", T0),
                                             "model": None, "unit": {"serial": "SN-NOMODEL",
                                                                     "model": None}}
                     ).status_code == 201
        before = _dump(fleet_url, "units", "stations", "runs", "run_parameters",
                       "trend_daily")
        for token, rec, key, status, kind, words in [
            # Another record under a stored key: neither its new unit nor its model.
            ("line-1", record(1, "GHOST-2", "line-1", T0, model="GHOST-MODEL"), None, 409,
             "conflicting-push", "already pushed its run 1"),
            ("line-1", record(1, "SN-1", "line-1", T0, model="IMU-B"), None, 409,
             "conflicting-push", "already pushed its run 1"),
            # Another station relabelling the unit line-1 made, or line-1 itself.
            ("line-2", record(1, "SN-1", "line-2", T0, model="IMU-B"), None, 409,
             "model-conflict", "is model 'IMU-A' in the fleet"),
            ("line-1", record(2, "SN-1", "line-1", T0, model="IMU-B"), None, 409,
             "model-conflict", "is model 'IMU-A' in the fleet"),
            # An Idempotency-Key of another run.
            ("line-1", record(3, "GHOST-3", "line-1", T0), "run-1-a", 409,
             "conflicting-push", "names run 1 of station 'line-1', not run 3"),
            # Refused on its content: nothing either.
            ("line-1", {**record(4, "GHOST-4", "line-1", T0), "ended_at": "0001-01-01T00:00Z"},
             None, 422, "invalid-push", "ended_at"),
            ("line-1", record(5, "GHOST-5", "line-2", T0), None, 403, "wrong-station",
             "belongs to station 'line-1'"),
        ]:
            _refused(_push(url, tokens[token], rec, key=key), status, kind, words)
        assert _dump(fleet_url, "units", "stations", "runs", "run_parameters",
                     "trend_daily") == before
        # What another station may do to line-1's unit: add its runs; a unit without a
        # model takes the first one named.
        assert _push(url, tokens["line-2"], record(1, "SN-1", "line-2", T0, model="IMU-A"),
                     key="run-1-b").status_code == 201
        assert _push(url, tokens["line-1"], record(9, "SN-NOMODEL", "line-1", T0,
                                                   model="IMU-C")).status_code == 201
        # The same run with its key again: already stored.
        assert _push(url, tokens["line-1"], first, key="run-1-a").status_code == 200
    with psycopg.connect(fleet_url) as conn:
        assert dict(conn.execute("SELECT serial, model FROM units").fetchall()) == {
            "SN-1": "IMU-A", "SN-NOMODEL": "IMU-C"}


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


def _with_param(name: str, value: Any) -> dict:
    rec = record(2, "SN-2", "line-1", T0)
    rec["coefficient_set"]["parameters"][0] = {
        **rec["coefficient_set"]["parameters"][0], "name": name, "value": value}
    return rec


def test_malformed_pushes_are_4xx_problems_and_store_nothing(fleet_url):
    push = create_token(fleet_url, "line-1", "push")
    good = json.dumps(record(2, "SN-2", "line-1", T0))
    many = record(2, "SN-2", "line-1", T0)
    many["coefficient_set"]["parameters"] += [
        {"name": f"p{i}", "value": 1.0, "sigma": 1.0} for i in range(10_000)]
    rec_file = ("record", ("record.json", good.encode(), "application/json"))
    cases: list[tuple[str, dict[str, Any], int, str]] = [
        ("100,000 deep", {"text": _nested(100_000)}, 422, "not JSON: nested too deep"),
        ("id 2^64", {"rec": {**record(2, "SN-2", "line-1", T0), "id": 2**64}}, 422,
         "beyond 64 bits"),
        ("id beyond bigint", {"rec": {**record(2, "SN-2", "line-1", T0), "id": 2**63}}, 422,
         "beyond 64 bits"),
        ("record_version beyond integer", {"rec": {**record(2, "SN-2", "line-1", T0),
                                                   "record_version": 2**40}}, 422,
         "record field 'record_version' is 1099511627776"),
        ("int value 2^70", {"rec": _with_param("kxx", 2**70)}, 422, "beyond 64 bits"),
        ("10^5000", {"text": good.replace('"duration_s": 600.0', '"duration_s": 1'
                                          + "0" * 5000)}, 422, "not JSON"),
        ("NaN", {"text": json.dumps(_with_param("kxx", float("nan")))}, 422,
         "record holds NaN, which is not a JSON number"),
        ("Infinity", {"text": json.dumps(_with_param("kxx", float("inf")))}, 422,
         "record holds Infinity, which is not a JSON number"),
        ("1e400", {"text": good.replace('"duration_s": 600.0', '"duration_s": 1e400')},
         422, "record holds the number inf: numbers must be finite"),
        ("1e200", {"rec": _with_param("kxx", 1e200)}, 422, "at most 1e+100 in magnitude"),
        ("NUL", {"rec": {**record(2, "SN-2", "line-1", T0), "operator": "al\x00ice"}}, 422,
         "NUL character"),
        ("NUL in a key", {"rec": {**record(2, "SN-2", "line-1", T0), "k\x00": 1}}, 422,
         "NUL character"),
        ("lone surrogate", {"text": good.replace('"alice"', '"al\\ud800ice"')}, 422,
         "lone surrogate"),
        ("lone low surrogate", {"text": good.replace('"alice"', '"al\\udc00\\ud800ice"')},
         422, "lone surrogate"),
        ("lone surrogate, raw", {"text": good.replace('"alice"', '"al\ud800ice"')}, 422,
         "not JSON"),
        ("unknown parameter", {"rec": _with_param("evil", 1.0)}, 422,
         "'evil' is not one of the model's parameters"),
        ("10,000 unknown parameters", {"rec": many}, 422, "'p0' is not one of the model's"),
        ("a huge record", {"rec": {**record(2, "SN-2", "line-1", T0),
                                   "reasons": ["x" * 2_000_000]}}, 422,
         "more than the fleet's limit of 1048576"),
        ("a profile with NaN", {"files": [rec_file, ("profile", (
            "profile.json", b'{"limits": NaN}', "application/json"))]}, 422,
         "the profile holds NaN"),
        ("an extra field", {"files": [rec_file], "data": {"evil": "1"}}, 422,
         "unknown parts 'evil'"),
        ("an extra file", {"files": [rec_file, ("evil", ("evil.exe", b"MZ", "x/y"))]}, 422,
         "unknown parts 'evil'"),
        ("two records", {"files": [rec_file, rec_file]}, 422, "repeated parts 'record'"),
        ("no record", {"files": [("profile", ("p.json", b"{}", "application/json"))]}, 422,
         "has no `record` part"),
    ]
    with FleetProcess(fleet_url, free_port()) as fleet:
        for name, how, status, words in cases:
            r = _push(fleet.url, push, **how)
            assert r.status_code == status, (name, r.status_code, r.text[:500])
            assert r.headers["content-type"] == PROBLEM, name
            assert words in r.json()["detail"], (name, r.json()["detail"][:300])
        # What the multipart parser refuses: more parts than a push has, a field part
        # beyond its size limit.
        for files, data in [([rec_file] + [("recording", (f"r{i}.npz", b"x", "x/y"))
                                           for i in range(4)], None),
                            ([("profile", ("p.json", b"{}", "application/json"))],
                             {"record": "x" * (1024 * 1024 + 1)})]:
            r = _push(fleet.url, push, files=files, data=data)
            _refused(r, 400, "invalid-request", "multipart body cannot be read")
        with psycopg.connect(fleet_url) as conn:
            for table in ("runs", "units", "run_parameters", "trend_daily"):
                assert conn.execute(f"SELECT count(*) FROM {table}").fetchone()[0] == 0, table
        # Still up, and a good push is stored.
        assert httpx.get(fleet.url + "/healthz").status_code == 200
        # Text the station may well send: escapes, a surrogate pair, an escaped backslash
        # before "u0000".
        fine = good.replace('"alice"', '"J\\u00fcrgen \\ud83d\\ude00 \\\\u0000"')
        assert _push(fleet.url, push, text=fine).status_code == 201
        fleet.log.seek(0)
        assert "Traceback" not in fleet.log.read()
