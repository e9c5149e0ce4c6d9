"""Damaged stored data and bad requests give problem+json answers that say what is wrong."""

from __future__ import annotations

import json

import httpx
import pytest

from station.store import runs as run_store
from station.store.tokens import create_token
from tests.test_api_support import api_server, store_light_run


@pytest.fixture
def api(db):
    _, secret = create_token(db, "mes")
    with api_server(db) as server, httpx.Client(
        base_url=server.url + "/api/v1", headers={"Authorization": f"Bearer {secret}"}
    ) as client:
        yield db, client


def _problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == status and body["detail"]
    return body


def test_damaged_raw_chunk_is_a_500_problem_not_a_404(api):
    db, client = api
    run_id = store_light_run(db, "DAMAGED-1")
    with db.write() as conn:
        rid = run_store.start_sequence(
            conn, run_id, phase="calibration", seq_key="s0", seq_id="1", position=0,
            attempt=1, spec={"id": "1", "inner_deg": 0.0, "outer_deg": 0.0,
                             "rotations": [["Y", 360.0]], "rate_dps": 30.0},
        )
        run_store.end_sequence(conn, rid, status="ok", windows=(0.0, 1.0, 13.0, 14.0))
        conn.execute(
            "INSERT INTO raw_chunks (run_id, seq_key, attempt, first_sample_index, n, codec, "
            "arrays) VALUES (?, 's0', 1, 0, 10, 'npz', ?)",
            (run_id, b"not an npz archive"),
        )
    body = _problem(client.get(f"/runs/{run_id}/recording"), 500)
    assert "raw chunk is not readable" in body["detail"] and "s0" in body["detail"]


def test_damaged_coefficients_are_a_500_problem(api):
    db, client = api
    run_id = store_light_run(db, "DAMAGED-2")
    unit_id = db.query_one("SELECT unit_id FROM runs WHERE id = ?", (run_id,))[0]
    with db.write() as conn:
        run_store.add_coefficient_set(
            conn, unit_id=unit_id, run_id=run_id, kind="solved",
            values={"gyro": {"matrix": [[1.0]]}}, errors=None, sigma=None, passed=None,
        )
    body = _problem(client.get(f"/runs/{run_id}/coefficients"), 500)
    assert "gyro.matrix is not 3x3" in body["detail"]
    # The record itself still reads: the set is shown as stored.
    rec = client.get(f"/runs/{run_id}").json()
    assert rec["coefficient_set"]["values"] == {"gyro": {"matrix": [[1.0]]}}


def test_bad_requests_name_the_parameter(api):
    _, client = api
    body = _problem(client.get("/runs", params={"sinse": "2026-01-01T00:00:00Z"}), 422)
    assert "'sinse'" in body["detail"] and "since" in body["detail"]
    body = _problem(client.get("/runs?outcome=PASS&outcome=FAIL"), 422)
    assert "outcome" in body["detail"]
    body = _problem(client.get("/runs", params={"limit": 0}), 422)
    assert "limit" in body["detail"]
    body = _problem(client.get("/runs", params={"outcome": "MAYBE"}), 422)
    assert "outcome" in body["detail"]
    _problem(client.get("/runs/0"), 422)
    no_coef = store_light_run(api[0], "NOCOEF-1", "FAIL", coefficients=False)
    body = _problem(client.get(f"/runs/{no_coef}/coefficients"), 404)
    assert "no coefficient set" in body["detail"]
    assert json.loads(client.get(f"/runs/{no_coef}").text)["coefficient_set"] is None
