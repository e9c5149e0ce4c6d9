"""Engineer and admin pages on a real SQLite database holding a simulated, processed run."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import AppSettings
from station.config import load_profile
from station.recording import recording_from_bytes
from station.store import open_database
from tests.users import csrf_of, login
from tests.web_seed import seed_simulated_run


@pytest.fixture(scope="module")
def station_db(tmp_path_factory, users_template):
    path = tmp_path_factory.mktemp("web") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    run_id = seed_simulated_run(db, "SN-0001", seed=3)
    seed_simulated_run(db, "SN-0002", seed=4)
    yield path, db, run_id
    db.close()


def client_for(station_db, name: str) -> TestClient:
    path, db, _ = station_db
    c = TestClient(create_app(AppSettings(db_path=path), db=db))
    assert login(c, name).status_code == 303
    return c


@pytest.fixture
def engineer(station_db):
    with client_for(station_db, "erik") as c:
        yield c


@pytest.fixture
def admin(station_db):
    with client_for(station_db, "ada") as c:
        yield c


def text_of(html: str) -> str:
    return " ".join(re.sub(r"<[^>]+>", " ", html).split())


def test_unit_search_by_prefix_model_outcome_and_date(engineer, station_db):
    _, db, run_id = station_db
    r = engineer.get("/units", params={"serial": "SN-000"})
    assert "SN-0001" in r.text and "SN-0002" in r.text
    outcome = db.query_one("SELECT outcome FROM runs WHERE id = ?", (run_id,))["outcome"]
    r = engineer.get("/units", params={"outcome": outcome, "model": "TAC-100"})
    assert "SN-0001" in r.text
    r = engineer.get("/units", params={"date_from": "2001-01-01", "date_to": "2001-01-02"})
    assert "No unit matches" in r.text
    r = engineer.get("/units", params={"serial": "XX"}, headers={"HX-Request": "true"})
    assert r.text.lstrip().startswith('<div id="units-table">')  # the partial alone
    assert engineer.get("/units", params={"date_from": "13/12/2026"}).status_code == 400


def test_exact_serial_goes_to_the_unit_history(engineer, station_db):
    _, _, run_id = station_db
    r = engineer.get("/units", params={"serial": "SN-0001"})
    assert r.url.path.startswith("/units/")
    assert f'href="/runs/{run_id}"' in r.text


def test_run_detail_shows_coefficients_with_sigma_limit_and_verdict(engineer, station_db):
    _, db, run_id = station_db
    r = engineer.get(f"/runs/{run_id}")
    assert r.status_code == 200
    cs = db.query_one("SELECT errors, sigma FROM coefficient_sets WHERE run_id = ?", (run_id,))
    errors, sigma = json.loads(cs["errors"]), json.loads(cs["sigma"])
    table = r.text[r.text.index('id="coefficients"'):r.text.index("</table>",
                                                                   r.text.index('id="coefficients"'))]
    row = re.search(r"<td>kxx</td>.*?</tr>", table, re.S).group(0)
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", row)
    # name, group, value (ppm), sigma (ppm), limit |value|, limit sigma, unit, verdict
    assert float(cells[2]) == pytest.approx(errors["kxx"] / 1e-6, rel=1e-4)
    assert float(cells[3]) == pytest.approx(sigma["kxx"] / 1e-6, rel=1e-2)
    limit = load_profile().limits["kxx"]  # the profile the seeded run used
    assert float(cells[4]) == pytest.approx(limit.max_abs / 1e-6)
    assert float(cells[5]) == pytest.approx(limit.max_sigma / 1e-6)
    assert cells[6] == "ppm" and cells[7] in ("PASS", "FAIL")
    assert table.count("<tr") == 25  # header + 24 parameters
    assert 'id="sequences"' in r.text and 'id="events"' in r.text
    assert "chart-residuals" in r.text


def test_sequence_plot_is_decimated_json(engineer, station_db):
    _, _, run_id = station_db
    r = engineer.get(f"/runs/{run_id}/sequences/s0/1/plot")
    assert r.status_code == 200
    spec = json.loads(re.search(r'<script type="application/json" id="chart-calibration-s0-1-gyro">'
                                r"(.*?)</script>", r.text, re.S).group(1))
    t, wx, wy, wz = spec["data"]
    assert 10 < len(t) <= 1500 and len(t) == len(wx) == len(wz)
    assert max(abs(v) for v in wx + wy + wz) > 1.0  # the sequence rotates at tens of deg/s


def test_recording_download_round_trips(engineer, station_db):
    _, db, run_id = station_db
    r = engineer.get(f"/runs/{run_id}/recording.npz")
    assert r.status_code == 200
    assert "attachment" in r.headers["content-disposition"]
    rec = recording_from_bytes(r.content)
    assert rec.serial == "SN-0001" and len(rec.sequences) == 17
    n_samples = db.query_one("SELECT sum(n) FROM raw_chunks WHERE run_id = ?", (run_id,))[0]
    assert sum(len(s.t) for s in rec.sequences) == n_samples
    assert np.all(np.isfinite(rec.sequences[0].dtheta))


def test_coefficients_download(engineer, station_db):
    _, _, run_id = station_db
    body = engineer.get(f"/runs/{run_id}/coefficients.json").json()
    assert body["serial"] == "SN-0001" and set(body["errors"]) >= {"kxx", "lz"}


def test_reprocess_shows_result_beside_original_and_keeps_it(engineer, station_db):
    _, db, run_id = station_db
    before = db.query_one("SELECT result FROM runs WHERE id = ?", (run_id,))["result"]
    n_sets = db.query_one("SELECT count(*) FROM coefficient_sets")[0]
    r = engineer.post(f"/runs/{run_id}/reprocess",
                      data={"iterations": "1", "csrf_token": csrf_of(engineer)})
    assert r.status_code == 200
    text = text_of(r.text)
    assert "Original" in text and "Re-processed" in text and "1 iterations" in text
    assert db.query_one("SELECT result FROM runs WHERE id = ?", (run_id,))["result"] == before
    assert db.query_one("SELECT count(*) FROM coefficient_sets")[0] == n_sets
    row = re.search(r"<td>kxx</td>(.*?)</tr>", r.text, re.S).group(1)
    original, new = (float(v) for v in re.findall(r'class="num">([-0-9.e+]+)<', row)[:2])
    # One linear pass against the converged original: same unit, same order of magnitude.
    assert new == pytest.approx(original, abs=max(50.0, abs(original) * 0.5))


def test_approval_is_recorded_once_and_audited(admin, station_db):
    _, db, run_id = station_db
    set_id = db.query_one("SELECT id FROM coefficient_sets WHERE run_id = ?", (run_id,))["id"]
    csrf = csrf_of(admin)
    r = admin.post(f"/runs/{run_id}/coefficients/{set_id}/approve", data={"csrf_token": csrf})
    assert r.status_code == 200 and "approved by ada" in r.text
    r = admin.post(f"/runs/{run_id}/coefficients/{set_id}/approve", data={"csrf_token": csrf})
    assert r.status_code == 409
    assert "coefficients.approve" in admin.get("/admin/audit").text


def test_trends_of_a_unit_and_across_units(engineer):
    r = engineer.get("/trends", params={"param": "lxx", "serial": "SN-0001"})
    assert r.status_code == 200
    assert "chart-unit" in r.text and 'data-kind="points"' in r.text  # 2 units: points
    assert "2 units" in text_of(r.text)
    assert engineer.get("/trends", params={"param": "bogus"}).status_code == 400


def test_profile_change_makes_a_new_version_and_keeps_the_old(admin, station_db):
    _, db, _ = station_db
    page = admin.get("/admin/profiles", params={"name": "default"}).text
    body = json.loads(re.search(r'<textarea name="body"[^>]*>(.*?)</textarea>', page, re.S)
                      .group(1).replace("&#34;", '"').replace("&quot;", '"'))
    body["limits"]["groups"]["gyro_scale"]["max_abs"] = 3000
    csrf = csrf_of(admin, "/admin/profiles")
    r = admin.post("/admin/profiles", data={"body": json.dumps(body), "csrf_token": csrf})
    assert r.status_code == 200 and "Saved default version 2" in r.text
    versions = db.query("SELECT version, body FROM limits_versions WHERE profile_name = 'default'"
                        " ORDER BY version")
    assert [v["version"] for v in versions] == [1, 2]
    assert json.loads(versions[0]["body"])["limits"]["groups"]["gyro_scale"]["max_abs"] == 5000
    bad = dict(body, windows={"length_s": -1})
    r = admin.post("/admin/profiles", data={"body": json.dumps(bad), "csrf_token": csrf})
    assert r.status_code == 422 and "Not saved" in r.text
    assert "profile.change" in admin.get("/admin/audit").text


def test_outbox_page_lists_delivery_state(admin, station_db):
    _, db, run_id = station_db
    with db.write() as conn:
        conn.execute("INSERT INTO outbox (run_id, payload, idempotency_key, status, attempts,"
                     " last_error) VALUES (?, '{}', 'k-1', 'failed', 5, 'connection refused')",
                     (run_id,))
    r = admin.get("/admin/outbox")
    assert "connection refused" in r.text and "failed</a>: 1" in r.text


def test_operator_panel_without_station_says_so_and_validates_serial(station_db):
    with client_for(station_db, "olga") as c:
        assert "without a station" in c.get("/").text
        csrf = csrf_of(c)
        r = c.post("/run/start", data={"serial": "SN-1", "csrf_token": csrf})
        assert r.status_code == 422 or r.status_code == 503


def test_missing_pages_are_404_pages(engineer):
    assert engineer.get("/runs/99999").status_code == 404
    r = engineer.get("/no/such/page")
    assert r.status_code == 404 and "There is no page" in r.text


def test_compare_two_runs_side_by_side(engineer, station_db):
    _, db, run_id = station_db
    other = db.query_one("SELECT r.id FROM runs r JOIN units u ON u.id = r.unit_id"
                         " WHERE u.serial = 'SN-0002'")["id"]
    r = engineer.get("/compare", params={"run": [run_id, other]})
    assert r.status_code == 200
    row = re.search(r"<td>lxx</td>(.*?)</tr>", r.text, re.S).group(1)
    a, sa, b, sb, diff, z = (float(v) for v in re.findall(r'class="num">([-0-9.e+]+)<', row))
    assert diff == pytest.approx(b - a, rel=1e-3, abs=1e-3)
    assert z == pytest.approx(diff / (sa**2 + sb**2) ** 0.5, rel=1e-2)
    assert engineer.get("/compare", params={"run": [run_id]}).status_code == 400
