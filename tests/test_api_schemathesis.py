"""schemathesis against the /api/v1 OpenAPI document of the web station (`create_app`),
served by uvicorn on loopback: no 5xx, every response (status, content type, headers,
body) as documented.

Driven through plain hypothesis `@given` (schemathesis' lazy pytest integration does not
work with the pytest version in use here).
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode

from app.main import create_app
from app.settings import AppSettings
from station.store import open_database
from station.store.tokens import create_token
from tests.test_api_support import ServerThread, store_calibrated_run, store_light_run

_SETTINGS = settings(
    max_examples=60,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    path = tmp_path_factory.mktemp("schemathesis") / "station.db"
    db = open_database(path)
    store_calibrated_run(db, "SIM-0001", seed=2)
    store_light_run(db, "LIGHT-1", "FAIL")
    _, secret = create_token(db, "schemathesis")
    server = ServerThread(create_app(AppSettings(db_path=path), db=db)).start()
    try:
        schema = schemathesis.openapi.from_url(server.url + "/api/v1/openapi.json")
        yield schema.include(path_regex=r"^/api/v1/"), f"Bearer {secret}"
    finally:
        server.stop()
        db.close()


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_api_conforms_to_its_openapi_document(api, mode):
    schema, auth = api

    @_SETTINGS
    @given(case=schema.as_strategy(generation_mode=mode))
    def check(case):
        if mode is GenerationMode.POSITIVE and case.query:
            # A cursor is opaque: any string the schema allows may still not be one this
            # API issued (400). Schema-valid cursors come only from the API itself.
            case.query.pop("cursor", None)
        case.call_and_validate(headers={"Authorization": auth})

    check()
