"""/api/v1 against a real uvicorn server on loopback and a real SQLite file."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from station.recording import recording_from_bytes
from station.srt.params import PARAM_NAMES
from station.store import open_database
from station.store.tokens import create_token, get_token, revoke_token
from tests.test_api_support import CALIBRATED_SERIAL, api_server, store_light_run

SERIAL = CALIBRATED_SERIAL


@pytest.fixture(scope="module")
def station(tmp_path_factory, calibrated_station):
    # A real run by the runner on the simulators (made once per session: tests/conftest.py).
    path = calibrated_station.copy(tmp_path_factory.mktemp("api"))
    db = open_database(path)
    run_id = calibrated_station.run_id
    for i in range(5):
        store_light_run(db, f"LIGHT-{i}", "FAIL" if i % 2 else "PASS")
    token, secret = create_token(db, "mes-test")
    with api_server(db) as server:
        yield {"db": db, "run_id": run_id, "url": server.url, "secret": secret,
               "token_id": token.id, "path": path}
    db.close()


@pytest.fixture
def client(station):
    with httpx.Client(
        base_url=station["url"] + "/api/v1",
        headers={"Authorization": f"Bearer {station['secret']}"},
        timeout=30,
    ) as c:
        yield c


def _assert_401(r: httpx.Response) -> None:
    assert r.status_code == 401
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.headers["www-authenticate"].startswith("Bearer")
    body = r.json()
    assert set(body) == {"type", "title", "status", "detail"}
    assert body["status"] == 401


def test_missing_wrong_and_revoked_tokens_get_401_without_data(station):
    url = station["url"] + "/api/v1/runs"
    _assert_401(httpx.get(url))
    _assert_401(httpx.get(url, headers={"Authorization": "Bearer srt_not-a-real-token"}))
    _assert_401(httpx.get(url, headers={"Authorization": "Basic dXNlcjpwdw=="}))
    _assert_401(httpx.get(url + f"/{station['run_id']}"))
    db = station["db"]
    token, secret = create_token(db, "short-lived")
    headers = {"Authorization": f"Bearer {secret}"}
    assert httpx.get(url, headers=headers).status_code == 200
    revoke_token(db, token.id)
    r = httpx.get(url + f"/{station['run_id']}", headers=headers)
    _assert_401(r)
    assert SERIAL not in r.text


def test_each_use_is_counted(station, client):
    before = get_token(station["db"], station["token_id"])
    for _ in range(3):
        assert client.get("/runs", params={"limit": 1}).status_code == 200
    after = get_token(station["db"], station["token_id"])
    assert after.use_count == before.use_count + 3
    assert after.last_used_at is not None and after.last_used_at >= (before.last_used_at or "")


def test_run_list_filters_and_order(station, client):
    r = client.get("/runs")
    assert r.status_code == 200
    runs = r.json()["runs"]
    assert len(runs) >= 6
    keys = [(x["started_at"], x["id"]) for x in runs]
    assert keys == sorted(keys, reverse=True)
    assert {x["serial"] for x in client.get("/runs", params={"serial": SERIAL}).json()["runs"]} \
        == {SERIAL}
    fails = client.get("/runs", params={"outcome": "FAIL"}).json()["runs"]
    assert fails and all(x["outcome"] == "FAIL" for x in fails)
    first = min(keys)
    asc = client.get("/runs", params={"since": first[0]}).json()
    asc_keys = [(x["started_at"], x["id"]) for x in asc["runs"]]
    assert asc_keys == sorted(asc_keys) and asc_keys[0] == first
    assert asc["next_cursor"]
    bad = client.get("/runs", params={"since": "2026-12-13T19:00:00"})
    assert bad.status_code == 422
    assert bad.headers["content-type"].startswith("application/problem+json")
    assert "time zone" in bad.json()["detail"]


def test_pagination_neither_skips_nor_repeats_while_runs_are_inserted(station, client):
    db = station["db"]
    existing = {x["id"] for x in client.get("/runs", params={"limit": 500}).json()["runs"]}
    for i in range(30):
        store_light_run(db, f"PAGE-{i % 4}")
    before_newest = {x["id"] for x in client.get("/runs", params={"limit": 500}).json()["runs"]}
    # Newest first: runs inserted while paging appear before page 1; none of the runs that
    # existed when paging began may be skipped or repeated.
    seen: list[int] = []
    cursor = None
    inserted = []
    while True:
        params = {"limit": 7, **({"cursor": cursor} if cursor else {})}
        page = client.get("/runs", params=params).json()
        seen += [x["id"] for x in page["runs"]]
        inserted.append(store_light_run(db, "PAGE-NEW"))
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert len(seen) == len(set(seen))
    assert set(seen) == before_newest
    assert existing <= set(seen)
    assert not set(inserted) & set(seen)
    # Ascending from `since`: runs inserted while paging show up at the end, once.
    since = "2000-01-01T00:00:00Z"
    seen_asc: list[int] = []
    cursor = None
    late = []
    for _ in range(100):
        params = {"since": since, "limit": 9, **({"cursor": cursor} if cursor else {})}
        page = client.get("/runs", params=params).json()
        seen_asc += [x["id"] for x in page["runs"]]
        if len(late) < 5:
            late.append(store_light_run(db, "PAGE-LATE"))
        elif not page["runs"]:
            break
        cursor = page["next_cursor"]
    assert len(seen_asc) == len(set(seen_asc))
    all_ids = {int(r["id"]) for r in db.query("SELECT id FROM runs")}
    assert set(seen_asc) == all_ids
    assert seen_asc[-len(late):] == late


def test_bad_cursor_is_a_problem(client):
    r = client.get("/runs", params={"cursor": "bm90IGEgY3Vyc29y"})
    assert r.status_code == 400
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "cursor" in r.json()["detail"]
    desc = client.get("/runs", params={"limit": 1}).json()["next_cursor"]
    r = client.get("/runs", params={"cursor": desc, "since": "2000-01-01T00:00:00Z"})
    assert r.status_code == 400


def test_run_record_is_complete_and_has_an_etag(station, client):
    run_id = station["run_id"]
    r = client.get(f"/runs/{run_id}")
    assert r.status_code == 200
    rec = r.json()
    assert rec["unit"]["serial"] == SERIAL
    assert rec["station"] == "sim-station"
    assert rec["operator"] == "alice"
    assert rec["software_version"]
    assert rec["config_hash"]
    assert rec["limits_version"]["profile_name"] == "api-test-short"
    assert rec["outcome"] == "PASS" and rec["status"] == "finished"
    assert rec["started_at"] and rec["ended_at"]
    params = rec["coefficient_set"]["parameters"]
    assert [p["name"] for p in params] == list(PARAM_NAMES)
    stored = json.loads(station["db"].query_one(
        "SELECT errors FROM coefficient_sets WHERE run_id = ?", (run_id,))["errors"])
    for p in params:
        assert p["value"] == stored[p["name"]]
        assert p["sigma"] is not None and p["sigma"] > 0
        assert p["limit"] is not None and p["verdict"] == "pass"
    calibration = [s for s in rec["sequences"] if s["phase"] == "calibration"]
    ok = {s["key"] for s in calibration if s["status"] == "ok"}
    assert len(ok) == 17
    assert all(s["start_window_s"] and s["measurements"] for s in calibration
               if s["status"] == "ok")
    etag = r.headers["etag"]
    again = client.get(f"/runs/{run_id}", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b""
    assert again.headers["etag"] == etag
    changed = client.get(f"/runs/{run_id}", headers={"If-None-Match": '"other"'})
    assert changed.status_code == 200
    missing = client.get("/runs/999999")
    assert missing.status_code == 404
    assert missing.headers["content-type"].startswith("application/problem+json")
    assert "999999" in missing.json()["detail"]


def test_etag_changes_when_the_record_changes(station, client):
    run_id = store_light_run(station["db"], "ETAG-1")
    etag = client.get(f"/runs/{run_id}").headers["etag"]
    with station["db"].write() as conn:
        conn.execute("UPDATE runs SET reasons = '[\"re-judged\"]' WHERE id = ?", (run_id,))
    r = client.get(f"/runs/{run_id}", headers={"If-None-Match": etag})
    assert r.status_code == 200 and r.headers["etag"] != etag


def test_unit_history_with_current_coefficients(station, client):
    r = client.get(f"/units/{SERIAL}")
    assert r.status_code == 200
    u = r.json()
    assert u["serial"] == SERIAL
    assert [x["id"] for x in u["runs"]] == [station["run_id"]]
    cur = u["current_coefficient_set"]
    assert cur is not None and cur["run_id"] == station["run_id"] and cur["kind"] == "solved"
    assert client.get("/units/NO-SUCH-UNIT").status_code == 404


def test_coefficients_csv_parses_back_to_the_same_numbers(station, client):
    run_id = station["run_id"]
    js = client.get(f"/runs/{run_id}/coefficients").json()
    r = client.get(f"/runs/{run_id}/coefficients", headers={"Accept": "text/csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [row["name"] for row in rows] == [t["name"] for t in js["table"]]
    assert len(rows) == 2 * (9 + 3 + 3)
    stored = json.loads(station["db"].query_one(
        'SELECT "values" FROM coefficient_sets WHERE run_id = ?', (run_id,))["values"])
    for row, t in zip(rows, js["table"], strict=True):
        assert float(row["value"]) == t["value"]  # exact, not approximately
        triad, quantity, axes = row["name"].split(".")
        idx = ["xyz".index(a) for a in axes]
        v = stored[triad][quantity]
        for i in idx:
            v = v[i]
        assert float(row["value"]) == v
        if t["sigma"] is None:
            assert row["sigma"] == "" and triad == "gyro" and quantity == "bias"
        else:
            assert float(row["sigma"]) == t["sigma"]
    sig = {p["name"]: p["sigma"] for p in js["coefficient_set"]["parameters"]}
    by_name = {row["name"]: row for row in rows}
    assert float(by_name["gyro.matrix.xy"]["sigma"]) == sig["nxy"] / 2
    assert float(by_name["accel.bias.z"]["sigma"]) == sig["lz"]


def test_downloaded_recording_is_accepted_by_processing(station, client, tmp_path):
    run_id = station["run_id"]
    r = client.get(f"/runs/{run_id}/recording")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/octet-stream"
    rec = recording_from_bytes(r.content)
    assert rec.serial == SERIAL and len(rec.sequences) == 17
    path = tmp_path / "run.npz"
    path.write_bytes(r.content)
    stored = json.loads(station["db"].query_one(
        "SELECT result FROM runs WHERE id = ?", (run_id,))["result"])
    if Path("station/commands/process.py").exists():
        out = subprocess.run(
            [sys.executable, "-m", "station.cli", "process", str(path), "--json"],
            capture_output=True, text=True, timeout=240,
        )
        assert out.returncode == 0, out.stderr
        errors = json.loads(out.stdout)["errors"]
    else:  # until the `process` command lands: the same pipeline it runs
        from station.srt.pipeline import SequenceData, process

        errors = process(
            [SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s,
                          s.end_window_s, s.rate_dps) for s in rec.sequences],
            rec.site,
        ).errors
    # Same raw data, same pipeline: the offline result agrees with the station's own far
    # inside the noise (iteration settings may differ, so not bit for bit).
    for name in PARAM_NAMES:
        sigma = stored["sigma"][name]
        assert abs(errors[name] - stored["errors"][name]) < 0.1 * sigma, name
    assert np.isfinite(list(errors.values())).all()
    no_raw = store_light_run(station["db"], "NORAW-1")
    r = client.get(f"/runs/{no_raw}/recording")
    assert r.status_code == 404 and "no completed sequence" in r.json()["detail"]
