"""`srt-station fleet serve` as a process on a real cluster: token scopes, the read API."""

from __future__ import annotations

import json
import subprocess

import httpx
import pytest

from tests.fleet_support import CLI, T0, FleetProcess, cli_token, create_token, record
from tests.pgcluster import free_port

pytestmark = pytest.mark.timeout(120)


def _push(url: str, token: str | None, rec: dict) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.post(url + "/ingest/v1/runs", headers=headers, files={
        "record": ("record.json", json.dumps(rec).encode(), "application/json")}, timeout=30)


def _get(url: str, token: str, path: str, **params) -> httpx.Response:
    return httpx.get(url + path, headers={"Authorization": f"Bearer {token}"},
                     params=params, timeout=30)


def test_tokens_scopes_are_enforced(fleet_url):
    made = cli_token(fleet_url, "line-1", "push")
    assert made["scope"] == "push" and made["token"].startswith("srt_")
    push1 = made["token"]
    reader = create_token(fleet_url, "mes", "read")
    with FleetProcess(fleet_url, free_port()) as fleet:
        url = fleet.url
        # No token, a made-up token: 401 with a problem body and a challenge.
        for token in (None, "srt_" + "x" * 43):
            r = _push(url, token, record(1, "SN-1", "line-1", T0))
            assert r.status_code == 401
            assert r.headers["content-type"] == "application/problem+json"
            assert r.headers["www-authenticate"].startswith("Bearer")
        # A read token cannot push; a push token cannot read.
        r = _push(url, reader, record(1, "SN-1", "line-1", T0))
        assert r.status_code == 403 and "needs a 'push' token" in r.json()["detail"]
        r = _get(url, push1, "/api/v1/runs")
        assert r.status_code == 403 and "needs a 'read' token" in r.json()["detail"]
        # A push token pushes only its own station's runs.
        r = _push(url, push1, record(1, "SN-1", "line-2", T0))
        assert r.status_code == 403 and "belongs to station 'line-1'" in r.json()["detail"]
        r = _push(url, push1, record(1, "SN-1", "line-1", T0))
        assert r.status_code == 201, r.text
        assert _push(url, push1, record(1, "SN-1", "line-1", T0)).status_code == 200
        # Not multipart: 415, saying what a push is.
        r = httpx.post(url + "/ingest/v1/runs", headers={"Authorization": f"Bearer {push1}"},
                       json=record(2, "SN-1", "line-1", T0))
        assert r.status_code == 415
        # Revoked (by name): refused at the very next request.
        p = subprocess.run([*CLI, "fleet", "token", "revoke", "line-1", "--database",
                            fleet_url], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        assert _push(url, push1, record(2, "SN-1", "line-1", T0)).status_code == 401
        # The reader sees the one run stored, with the station the token named.
        page = _get(url, reader, "/api/v1/runs").json()
        assert [(r["serial"], r["station"], r["station_run_id"]) for r in page["runs"]] == [
            ("SN-1", "line-1", 1)]
    listing = subprocess.run([*CLI, "fleet", "token", "list", "--database", fleet_url,
                              "--json"], capture_output=True, text=True, timeout=60)
    tokens = {t["name"]: t for t in json.loads(listing.stdout)}
    assert tokens["line-1"]["revoked_at"] and not tokens["mes"]["revoked_at"]
    assert tokens["mes"]["last_used_at"] is not None
    assert "token" not in tokens["mes"] and "token_hash" not in tokens["mes"]


def test_read_api_pages_records_and_errors(fleet_url):
    push = {s: create_token(fleet_url, s, "push") for s in ("line-1", "line-2")}
    reader = create_token(fleet_url, "mes", "read")
    with FleetProcess(fleet_url, free_port()) as fleet:
        url = fleet.url
        for i in range(1, 6):
            st = "line-1" if i % 2 else "line-2"
            assert _push(url, push[st], record(i, f"SN-{i % 3}", st,
                                               T0.replace(hour=i))).status_code == 201
        first = _get(url, reader, "/api/v1/runs", limit=2).json()
        second = _get(url, reader, "/api/v1/runs", limit=2, cursor=first["next_cursor"]).json()
        third = _get(url, reader, "/api/v1/runs", limit=2, cursor=second["next_cursor"]).json()
        ids = [r["station_run_id"] for p in (first, second, third) for r in p["runs"]]
        assert ids == [5, 4, 3, 2, 1] and third["next_cursor"] is None
        only2 = _get(url, reader, "/api/v1/runs", station="line-2").json()["runs"]
        assert {r["station"] for r in only2} == {"line-2"} and len(only2) == 2
        # A record: the station's document with the fleet's id; ETag and 304.
        rid = first["runs"][0]["id"]
        r = _get(url, reader, f"/api/v1/runs/{rid}")
        body = r.json()
        assert (body["id"], body["station"], body["station_run_id"]) == (rid, "line-1", 5)
        assert len(body["coefficient_set"]["parameters"]) == 24
        r304 = httpx.get(url + f"/api/v1/runs/{rid}", headers={
            "Authorization": f"Bearer {reader}", "If-None-Match": r.headers["etag"]})
        assert r304.status_code == 304
        unit = _get(url, reader, "/api/v1/units/SN-1").json()
        assert unit["stations"] == ["line-1", "line-2"]
        trend = _get(url, reader, "/api/v1/trends", param="kxx", by="station").json()
        assert trend["n_runs"] == 5 and {s["group"] for s in trend["series"]} == {
            "line-1", "line-2"}
        # Errors are problem+json and say what is wrong.
        for path, params, status, words in [
            (f"/api/v1/runs/{rid}/recording", {}, 404, "has no recording"),
            ("/api/v1/runs/999999", {}, 404, "no run 999999"),
            ("/api/v1/units/NOPE", {}, 404, "no unit with serial"),
            ("/api/v1/runs", {"cursor": "garbage"}, 400, "not a cursor"),
            ("/api/v1/runs", {"sinse": "2026-01-01T00:00:00Z"}, 422, "unknown query"),
            ("/api/v1/runs", {"since": "2026-01-01T00:00:00"}, 422, "time zone"),
        ]:
            r = _get(url, reader, path, **params)
            assert r.status_code == status, (path, r.text)
            assert r.headers["content-type"] == "application/problem+json"
            assert words in r.json()["detail"], r.json()


def test_two_server_processes_share_one_port(fleet_url):
    push = create_token(fleet_url, "line-1", "push")
    with FleetProcess(fleet_url, free_port(), "--processes", "2") as fleet:
        codes = [_push(fleet.url, push, record(i, f"SN-{i}", "line-1", T0)).status_code
                 for i in range(1, 9)]
        assert codes == [201] * 8
        assert _push(fleet.url, push, record(1, "SN-1", "line-1", T0)).status_code == 200
    r = subprocess.run([*CLI, "fleet", "serve", "--database", fleet_url, "--processes", "2",
                        "--port", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs a fixed --port" in r.stderr
