"""The OpenAPI document serves generated clients (issue 19): one `Problem` component that
every error response refers to, so openapi-python-client (run here offline, from the
station's own document) gives typed error models; and the document is the one path of
/api/v1 that needs no token (docs/formats.md section 6)."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from app.main import create_app
from app.settings import station_settings
from station.store.tokens import create_token
from tests.test_api_support import ServerThread

GENERATOR = Path(sys.executable).parent / "openapi-python-client"
PROBLEM_REF = {"$ref": "#/components/schemas/Problem"}


@pytest.fixture
def station(db, tmp_path):
    """The web station's own app on a real server, and a token of its API."""
    _, secret = create_token(db, "mes")
    server = ServerThread(create_app(station_settings(tmp_path / "station.db", "x", None),
                                     station=None, db=db)).start()
    try:
        yield server, secret
    finally:
        server.stop()


def test_every_error_response_refers_to_the_one_problem_schema(station) -> None:
    server, _ = station
    r = httpx.get(server.url + "/api/v1/openapi.json")  # no token: the document is public
    assert r.status_code == 200
    doc = r.json()
    assert doc["components"]["schemas"]["Problem"]["required"] == [
        "type", "title", "status", "detail"]
    errors = [(path, method, status, answer) for path, ops in doc["paths"].items()
              if path.startswith("/api/v1/") for method, op in ops.items()
              for status, answer in op["responses"].items() if status[0] in "45"]
    assert len(errors) > 20
    for path, method, status, answer in errors:
        assert answer["content"] == {"application/problem+json": {"schema": PROBLEM_REF}}, (
            method, path, status)


def test_every_other_api_path_needs_a_token(station) -> None:
    server, _ = station
    doc = httpx.get(server.url + "/api/v1/openapi.json").json()
    for path in doc["paths"]:
        url = server.url + path.replace("{run_id}", "1").replace("{serial}", "X")
        r = httpx.get(url, params={"runs": "1,2"} if "repeatability" in path else None)
        assert r.status_code == 401, path
        assert r.json()["type"].endswith("/unauthorized")


def test_a_generated_client_gets_typed_problems(station, tmp_path: Path) -> None:
    server, secret = station
    schema = tmp_path / "openapi.json"
    schema.write_text(json.dumps(httpx.get(server.url + "/api/v1/openapi.json").json()))
    out = subprocess.run(
        [str(GENERATOR), "generate", "--path", str(schema), "--output-path",
         str(tmp_path / "srt_client"), "--meta", "none"],
        capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert (tmp_path / "srt_client" / "models" / "problem.py").is_file(), out.stdout + out.stderr
    # One error model, not one per response (GetRunResponse404, ...).
    assert not list((tmp_path / "srt_client" / "models").glob("*response_4*"))
    sys.path.insert(0, str(tmp_path))
    try:
        client_mod = importlib.import_module("srt_client.client")
        get_run = importlib.import_module("srt_client.api.mes.get_run")
        problem_cls = importlib.import_module("srt_client.models.problem").Problem
        client = client_mod.AuthenticatedClient(base_url=server.url, token=secret)
        answer = get_run.sync_detailed(run_id=987654, client=client)
        assert answer.status_code == 404
        assert isinstance(answer.parsed, problem_cls)
        assert answer.parsed.type_ == "https://srt-station.invalid/problems/not-found"
        assert answer.parsed.status == 404 and "987654" in answer.parsed.detail
        wrong = client_mod.AuthenticatedClient(base_url=server.url, token="srt_wrong")
        answer = get_run.sync_detailed(run_id=1, client=wrong)
        assert isinstance(answer.parsed, problem_cls) and answer.parsed.status == 401
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m == "srt_client" or m.startswith("srt_client.")]:
            del sys.modules[name]


def test_the_fleet_document_refers_to_the_same_problem(fleet_url) -> None:
    from fleet.db import FleetDatabase
    from fleet.server import create_fleet_app

    db = FleetDatabase(fleet_url)
    try:
        doc = create_fleet_app(db).openapi()
    finally:
        db.close()
    assert "Problem" in doc["components"]["schemas"]
    errors = [(path, status, answer) for path, ops in doc["paths"].items()
              for op in ops.values() for status, answer in op["responses"].items()
              if status[0] in "45"]
    assert errors
    for path, status, answer in errors:
        assert answer["content"] == {"application/problem+json": {"schema": PROBLEM_REF}}, (
            path, status)
