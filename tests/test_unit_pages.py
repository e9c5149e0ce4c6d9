"""A unit's page is addressed by its serial number; the numeric form of old links redirects."""

from __future__ import annotations

import shutil
from urllib.parse import quote

import pytest

from station.store import open_database
from tests.stored_runs import store_light_run
from tests.users import page_client


@pytest.fixture(scope="module")
def station_db(tmp_path_factory, users_template):
    path = tmp_path_factory.mktemp("units") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    runs = {s: store_light_run(db, s) for s in
            ("IMU-2026-0042", "IMU/7 #2?", "2", "SN-ONLY")}
    yield path, db, runs
    db.close()


@pytest.fixture
def engineer(station_db):
    path, db, _ = station_db
    with page_client(path, db, "erik") as c:
        yield c


def unit_id(db, serial: str) -> int:
    return int(db.query_one("SELECT id FROM units WHERE serial = ?", (serial,))["id"])


def test_unit_page_by_serial(engineer, station_db):
    _, _, runs = station_db
    r = engineer.get("/units/IMU-2026-0042")
    assert r.status_code == 200
    assert "<h1>Unit IMU-2026-0042</h1>" in r.text
    assert f'href="/runs/{runs["IMU-2026-0042"]}"' in r.text


def test_serials_with_any_characters_are_linked_and_found(engineer, station_db):
    _, _, runs = station_db
    odd = "IMU/7 #2?"
    path = "/units/" + quote(odd, safe="")
    assert path == "/units/IMU%2F7%20%232%3F"
    r = engineer.get(path)
    assert r.status_code == 200 and "<h1>Unit IMU/7 #2?</h1>" in r.text
    # The run page and the unit list link to it the same way.
    assert f'href="{path}"' in engineer.get(f"/runs/{runs[odd]}").text
    assert f'href="{path}"' in engineer.get("/units").text


def test_numeric_form_redirects_to_the_serial(engineer, station_db):
    _, db, _ = station_db
    uid = unit_id(db, "SN-ONLY")
    r = engineer.get(f"/units/{uid}", follow_redirects=False)
    assert r.status_code == 308 and r.headers["location"] == "/units/SN-ONLY"
    assert engineer.get(f"/units/{uid}").url.path == "/units/SN-ONLY"


def test_a_serial_that_looks_like_a_number_is_a_serial_first(engineer, station_db):
    _, db, _ = station_db
    assert unit_id(db, "2") != 2  # unit 2 is "IMU/7 #2?": the serial "2" must win
    r = engineer.get("/units/2", follow_redirects=False)
    assert r.status_code == 200 and "<h1>Unit 2</h1>" in r.text


def test_unknown_serial_is_a_404_that_says_so(engineer):
    r = engineer.get("/units/IMU-2099-9999")
    assert r.status_code == 404
    assert "no unit has the serial number “IMU-2099-9999”" in r.text
    for path in ("/units/0", f"/units/{2**63}", "/units/99999"):
        r = engineer.get(path, follow_redirects=False)
        assert r.status_code == 404 and "There is no page" in r.text, path


def test_scanned_serial_search_goes_to_the_serial_page(engineer):
    r = engineer.get("/units", params={"serial": "IMU-2026-0042"}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/units/IMU-2026-0042"


def test_operator_cannot_open_unit_pages(station_db):
    path, db, _ = station_db
    with page_client(path, db, "olga") as c:
        assert c.get("/units/IMU-2026-0042").status_code == 403
