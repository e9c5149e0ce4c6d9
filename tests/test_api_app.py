"""The API as the web station's `create_app` mounts it, served by uvicorn on loopback."""

from __future__ import annotations

import httpx

from app.main import create_app
from app.settings import AppSettings
from station.store import open_database
from station.store.tokens import create_token
from tests.test_api_support import ServerThread, store_light_run


def test_create_app_mounts_the_api_at_v1(tmp_path):
    path = tmp_path / "station.db"
    db = open_database(path)
    run_id = store_light_run(db, "APP-1")
    _, secret = create_token(db, "mes")
    server = ServerThread(create_app(AppSettings(db_path=path), db=db)).start()
    try:
        base = server.url + "/api/v1"
        r = httpx.get(base + "/runs", headers={"Authorization": f"Bearer {secret}"})
        assert r.status_code == 200
        assert [x["id"] for x in r.json()["runs"]] == [run_id]
        r = httpx.get(base + f"/runs/{run_id}")
        assert r.status_code == 401
        assert r.headers["content-type"].startswith("application/problem+json")
        doc = httpx.get(base + "/openapi.json").json()
        for p in ("/runs", "/runs/{run_id}", "/units/{serial}", "/runs/{run_id}/coefficients",
                  "/runs/{run_id}/recording"):
            assert "/api/v1" + p in doc["paths"]
        assert doc["paths"]["/api/v1/runs"]["get"]["security"]
    finally:
        server.stop()
        db.close()
