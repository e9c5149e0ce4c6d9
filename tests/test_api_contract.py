"""One /api/v1 contract, two servers: every test here runs against the station (its SQLite
file, a real uvicorn on loopback) and against the fleet server (`srt-station fleet serve`
on a real PostgreSQL cluster) holding the same runs, pushed by `srt-station push`.

The fleet numbers runs its own way; a run is matched across the two by `station_run_id`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import subprocess

import httpx
import pytest

from app.api.cursor import Cursor
from app.api.schemas import RunPage, RunRecord, UnitHistory
from station.store import open_database
from station.store.tokens import create_token as station_token
from tests.fleet_support import CLI, FleetProcess, create_token
from tests.pgcluster import free_port
from tests.test_api_support import api_server, store_calibrated_run, store_light_run

pytestmark = pytest.mark.timeout(300)

STATION = "station-1"  # the station name of tests/stored_runs.py's runs
OUTCOMES = ["PASS", "FAIL", "PASS", "ABORTED", "FAIL", "PASS", "PASS"]


@pytest.fixture(scope="module")
def servers(tmp_path_factory, pg_cluster, fleet_template):
    path = tmp_path_factory.mktemp("contract") / "station.db"
    db = open_database(path)
    calibrated = store_calibrated_run(db, "CAL-1")  # with raw data: it has a recording
    light = [store_light_run(db, f"SN-{i % 3}", outcome) for i, outcome in enumerate(OUTCOMES)]
    _, station_secret = station_token(db, "mes-contract")
    url = pg_cluster.create_database("fleet_contract", template=fleet_template)
    push_secret = create_token(url, STATION, "push")
    fleet_secret = create_token(url, "mes-contract", "read")
    try:
        with api_server(db) as station, FleetProcess(url, free_port()) as fleet:
            p = subprocess.run([*CLI, "push", "--db", str(path), "--fleet-url", fleet.url,
                                "--fleet-token", push_secret, "--json"],
                               capture_output=True, text=True, timeout=120)
            assert p.returncode == 0, p.stderr
            yield {
                "station": (station.url, station_secret),
                "fleet": (fleet.url, fleet_secret),
                "calibrated": calibrated, "light": light, "db": db,
            }
    finally:
        db.close()
        pg_cluster.drop_database("fleet_contract")


@pytest.fixture(params=["station", "fleet"])
def api(request, servers):
    url, secret = servers[request.param]
    with httpx.Client(base_url=url + "/api/v1", timeout=30,
                      headers={"Authorization": f"Bearer {secret}"}) as client:
        client.which = request.param
        yield client


def _by_station_run(client: httpx.Client, station_run_id: int) -> int:
    """The server's id of the station's run `station_run_id`."""
    runs = client.get("/runs", params={"limit": 500}).json()["runs"]
    return next(r["id"] for r in runs if r["station_run_id"] == station_run_id)


def _all_pages(client: httpx.Client, **params) -> list[dict]:
    runs, cursor = [], None
    for _ in range(50):
        page = client.get("/runs", params={**params, **({"cursor": cursor} if cursor else {})})
        assert page.status_code == 200, page.text
        body = RunPage.model_validate(page.json())
        runs += page.json()["runs"]
        cursor = body.next_cursor
        if cursor is None or not body.runs:
            return runs
    raise AssertionError("the pages never ended")


def test_listing_pages_filters_and_schema(api, servers):
    every = [servers["calibrated"], *servers["light"]]
    newest_first = _all_pages(api, limit=3)
    assert sorted(r["station_run_id"] for r in newest_first) == sorted(every)
    keys = [(r["started_at"], r["id"]) for r in newest_first]
    assert keys == sorted(keys, reverse=True) and len(set(keys)) == len(keys)
    assert {r["station"] for r in newest_first} == {STATION}
    oldest_first = _all_pages(api, limit=2, since="2000-01-01T00:00:00Z")
    assert [r["station_run_id"] for r in oldest_first] == [
        r["station_run_id"] for r in reversed(newest_first)]
    fails = api.get("/runs", params={"outcome": "FAIL"}).json()["runs"]
    assert sorted(r["station_run_id"] for r in fails) == sorted(
        rid for rid, o in zip(servers["light"], OUTCOMES, strict=True) if o == "FAIL")
    sn1 = api.get("/runs", params={"serial": "SN-1"}).json()["runs"]
    assert {r["serial"] for r in sn1} == {"SN-1"} and len(sn1) == 2
    assert len(api.get("/runs", params={"station": STATION}).json()["runs"]) == len(every)
    assert api.get("/runs", params={"station": "elsewhere"}).json()["runs"] == []


def test_record_is_the_stations_with_an_etag(api, servers):
    rid = _by_station_run(api, servers["calibrated"])
    r = api.get(f"/runs/{rid}")
    assert r.status_code == 200
    rec = RunRecord.model_validate(r.json())
    assert (rec.id, rec.station_run_id, rec.station) == (rid, servers["calibrated"], STATION)
    assert rec.coefficient_set is not None and len(rec.coefficient_set.parameters) == 24
    assert len(rec.sequences) >= 17
    again = api.get(f"/runs/{rid}", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.headers["etag"] == r.headers["etag"]


def test_same_record_coefficients_and_recording_on_both(servers):
    """What the fleet serves is what the station serves, byte for byte where it can be."""
    got = {}
    for which in ("station", "fleet"):
        url, secret = servers[which]
        with httpx.Client(base_url=url + "/api/v1", timeout=30,
                          headers={"Authorization": f"Bearer {secret}"}) as c:
            rid = _by_station_run(c, servers["calibrated"])
            record = c.get(f"/runs/{rid}").json()
            csv_text = c.get(f"/runs/{rid}/coefficients", headers={"Accept": "text/csv"}).text
            recording = c.get(f"/runs/{rid}/recording")
            got[which] = (record, csv_text, recording)
    (s_rec, s_csv, s_npz), (f_rec, f_csv, f_npz) = got["station"], got["fleet"]
    assert {k: v for k, v in f_rec.items() if k != "id"} == \
        {k: v for k, v in s_rec.items() if k != "id"}
    assert f_csv == s_csv and len(list(csv.DictReader(io.StringIO(s_csv)))) == 30
    assert f_npz.content == s_npz.content
    sha = hashlib.sha256(s_npz.content).hexdigest()
    assert f_npz.headers["etag"] == s_npz.headers["etag"] == f'"{sha}"'


def test_unit_history(api, servers):
    r = api.get("/units/SN-0")
    assert r.status_code == 200
    unit = UnitHistory.model_validate(r.json())
    expected = [rid for i, rid in enumerate(servers["light"]) if i % 3 == 0]
    assert sorted(x.station_run_id for x in unit.runs) == expected
    assert unit.stations == [STATION]
    assert unit.current_coefficient_set is not None
    assert unit.current_coefficient_set.passed is True
    newest_passed = max(rid for i, rid in enumerate(servers["light"])
                        if i % 3 == 0 and OUTCOMES[i] == "PASS")
    current = next(r for r in unit.runs if r.id == unit.current_run_id)
    assert current.station_run_id == newest_passed


@pytest.mark.parametrize(("path", "params", "status", "words"), [
    ("/runs/999999", {}, 404, "no run 999999"),
    ("/units/NO-SUCH", {}, 404, "no unit with serial"),
    ("/runs", {"cursor": "garbage"}, 400, "not a cursor"),
    ("/runs", {"sinse": "2026-01-01T00:00:00Z"}, 422, "unknown query"),
    ("/runs", {"since": "2026-01-01T00:00:00"}, 422, "time zone"),
    ("/runs", {"limit": "0"}, 422, "limit"),
])
def test_errors_are_problems(api, path, params, status, words):
    r = api.get(path, params=params)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert set(body) == {"type", "title", "status", "detail"} and body["status"] == status
    assert words in body["detail"], body


def test_a_cursor_keeps_its_direction(api):
    desc = api.get("/runs", params={"limit": 1}).json()["next_cursor"]
    r = api.get("/runs", params={"cursor": desc, "since": "2000-01-01T00:00:00Z"})
    assert r.status_code == 400 and "repeat the filters" in r.json()["detail"]
    # A cursor of the right shape around a time that is not one: refused, not a 500.
    forged = Cursor("yesterday", 1, "desc").encode()
    r = api.get("/runs", params={"cursor": forged})
    assert r.status_code == 400 and "not a cursor" in r.json()["detail"]


def test_tokens(api):
    for headers in ({}, {"Authorization": "Bearer srt_" + "x" * 43},
                    {"Authorization": "Basic dXNlcjpwdw=="}):
        r = httpx.get(str(api.base_url).rstrip("/") + "/runs", headers=headers, timeout=30)
        assert r.status_code == 401, headers
        assert r.headers["content-type"] == "application/problem+json"
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert "SN-" not in r.text
    assert json.loads(api.get("/runs", params={"limit": 1}).text)["limit"] == 1
