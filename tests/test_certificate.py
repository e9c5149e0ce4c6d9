"""The calibration certificate: a real run's page and PDF render its stored record, and a
run without a result gets a page that says why it has none.

A run calibrated by the runner on the simulated fixture and IMU, plus runs stored the
way the runner stores them for the cases a real run would take long to reach.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import sys

import pypdf
import pytest

from app.settings import AppSettings
from station.config import load_profile
from station.srt.params import PARAM_NAMES
from station.states import Outcome, RunStatus
from station.store import open_database
from station.store import runs as store_runs
from station.store.recordings import stored_digest
from station.store.tokens import create_token
from station.verdict import (
    OnFail,
    Verdict,
    VerdictTable,
    judge_parameter,
    residual_check,
    verification_checks,
)
from tests.stored_runs import new_run, store_light_run
from tests.test_api_support import CALIBRATED_SERIAL
from tests.users import csrf_of, page_client

SERIAL = CALIBRATED_SERIAL


@pytest.fixture(scope="module")
def station(tmp_path_factory, calibrated_station):
    # The three users and a run by the runner, Modbus fixture, KVH IMU on a pty (made once
    # per session: tests/conftest.py).
    path = calibrated_station.copy(tmp_path_factory.mktemp("cert"))
    db = open_database(path)
    run_id = calibrated_station.run_id
    _, secret = create_token(db, "mes")
    yield {"db": db, "path": path, "run_id": run_id, "secret": secret}
    db.close()


def app_client(station, name: str | None = None):
    return page_client(station["path"], station["db"], name)


@pytest.fixture
def engineer(station):
    with app_client(station, "erik") as c:
        yield c


@pytest.fixture
def api(station):
    with app_client(station) as c:
        c.headers["Authorization"] = f"Bearer {station['secret']}"
        yield c


def cells(html: str, table_id: str) -> list[list[str]]:
    body = html[html.index(f'id="{table_id}"'):]
    body = body[:body.index("</table>")]
    rows = re.findall(r"<tr[^>]*>(.*?)</tr>", body, re.S)
    return [[" ".join(re.sub(r"<[^>]+>", " ", c).split())
             for c in re.findall(r"<td[^>]*>(.*?)</td>", r, re.S)] for r in rows if "<td" in r]


def pdf_pages(body: bytes) -> int:
    return len(pypdf.PdfReader(io.BytesIO(body)).pages)


def pdf_text(body: bytes) -> str:
    return " ".join(p.extract_text() for p in pypdf.PdfReader(io.BytesIO(body)).pages)


def test_certificate_states_the_run_record_and_its_stored_verdicts(engineer, station):
    db, run_id = station["db"], station["run_id"]
    r = engineer.get(f"/runs/{run_id}/certificate")
    assert r.status_code == 200
    html = r.text
    run = db.query_one("SELECT r.*, s.name AS station FROM runs r JOIN stations s"
                       " ON s.id = r.station_id WHERE r.id = ?", (run_id,))
    site = json.loads(run["site"])
    assert SERIAL in html and run["operator"] in html and run["station"] in html
    assert f"latitude {site['latitude_deg']:.4f}°" in html
    assert "gravity 9.8" in html and "api-test-short v1" in html
    assert f"srt-station {run['software_version']}" in html
    # The fixture as it identified itself when the run homed it (the simulator's registers).
    fixture = db.query_one("SELECT data FROM events WHERE run_id = ? AND kind = 'fixture'"
                           " AND json_extract(data, '$.device_id') IS NOT NULL", (run_id,))
    fx = json.loads(fixture["data"])
    assert f"device {fx['device_id']}, firmware {fx['firmware_version']}" in html
    # Every coefficient with value, sigma, limits and verdict, in the stored table's order
    # and display units.
    table = store_runs.solved_verdicts(db, run_id)
    rows = cells(html, "cert-coefficients")
    assert [row[0] for row in rows] == [p.name for p in table.parameters] == list(PARAM_NAMES)
    for row, p in zip(rows, table.parameters, strict=True):
        assert float(row[2]) == pytest.approx(p.display(p.value), rel=1e-4)
        assert float(row[3]) == pytest.approx(p.display(p.sigma), rel=1e-2)
        assert float(row[4]) == pytest.approx(p.display(p.max_abs), rel=1e-4)
        assert row[7] == {"pass": "PASS", "fail": "FAIL"}[p.verdict]
    assert cells(html, "cert-checks")[0][0] == "fit residual RMS"
    assert 'id="cert-result"' in html and ">PASS<" in html


def test_recording_hash_is_that_of_the_downloaded_file(engineer, api, station):
    db, run_id = station["db"], station["run_id"]
    page = engineer.get(f"/runs/{run_id}/certificate").text
    with db.read() as conn:
        digest = stored_digest(conn, run_id)
    assert digest is not None and f"<code class=\"hash\">{digest.sha256}</code>" in page
    web = engineer.get(f"/runs/{run_id}/recording.npz")
    mes = api.get(f"/api/v1/runs/{run_id}/recording")
    for download in (web, mes):
        assert download.status_code == 200
        assert hashlib.sha256(download.content).hexdigest() == digest.sha256
        assert len(download.content) == digest.size_bytes
        assert download.headers["repr-digest"].startswith("sha-256=:")
    # Made once: later certificates read the stored digest.
    assert db.query_one("SELECT count(*) AS n FROM recording_digests")["n"] == 1


def test_certificate_renders_the_stored_table_not_a_new_judgement(engineer, station):
    """A stored verdict a new judgement would contradict is shown as stored."""
    db = station["db"]
    run_id = store_light_run(db, "SN-STORED-1")  # kxx 10 ppm: within every limit
    with db.write() as conn:
        row = conn.execute("SELECT id, verdicts FROM coefficient_sets WHERE run_id = ?",
                           (run_id,)).fetchone()
        table = json.loads(row["verdicts"])
        table["parameters"][0].update(verdict="fail", reason="kxx failed as stored")
        conn.execute("UPDATE coefficient_sets SET verdicts = ? WHERE id = ?",
                     (json.dumps(table), row["id"]))
    html = engineer.get(f"/runs/{run_id}/certificate").text
    assert cells(html, "cert-coefficients")[0][0] == "kxx"
    assert cells(html, "cert-coefficients")[0][7] == "FAIL"
    assert "no recording stored" in html  # a run without raw data


def test_pdf_of_the_page_and_from_the_api(engineer, api, station):
    run_id = station["run_id"]
    r = engineer.get(f"/runs/{run_id}/certificate.pdf")
    assert r.status_code == 200 and r.headers["content-type"] == "application/pdf"
    assert f'filename="{SERIAL}-run{run_id}-certificate.pdf"' in r.headers["content-disposition"]
    assert 1 <= pdf_pages(r.content) <= 2
    text = pdf_text(r.content)
    assert SERIAL in text and "Calibration certificate" in text and "kxx" in text
    m = api.get(f"/api/v1/runs/{run_id}/certificate")
    assert m.status_code == 200 and m.headers["content-type"] == "application/pdf"
    assert 1 <= pdf_pages(m.content) <= 2 and SERIAL in pdf_text(m.content)
    with app_client(station) as anonymous:
        assert anonymous.get(f"/api/v1/runs/{run_id}/certificate").status_code == 401


def _run_with_worst_case_table(db) -> int:
    """A FAIL run with 33 parameters (24 SRT and 9 g-sensitivities, as a processing that
    estimates them stores them), all 24 verification checks, noise figures and long
    reasons: the most a certificate has to hold."""
    profile = load_profile()
    rows = [judge_parameter(n, 2e-3 if n == "kxx" else 1e-5, 1e-7, 1e-3, 2e-4)
            for n in PARAM_NAMES]
    rows += [judge_parameter(f"g{a}{b}", 1e-5, 1e-6, None, None)
             for a in "xyz" for b in "xyz"]
    checks = [residual_check(3e-3, 2e-3),
              *verification_checks(dict.fromkeys(PARAM_NAMES, 1e-4),
                                   dict.fromkeys(PARAM_NAMES, 2e-5))]
    table = VerdictTable(tuple(rows), tuple(checks))
    noise = {k: {"x": 0.01, "y": 0.011, "z": 0.012} for k in (
        "arw_deg_rt_h", "vrw_mps_rt_h", "gyro_bias_instability_deg_h",
        "accel_bias_instability_ug")}
    noise["gyro_bias_instability_is_bound"] = True
    with db.write() as conn:
        run_id = store_runs.create_run(conn, new_run("SN-WORST-1", profile=profile))
        store_runs.add_coefficient_set(
            conn, unit_id=store_runs.unit_id(conn, "SN-WORST-1"), run_id=run_id,
            kind="solved", values={}, errors={p.name: p.value for p in rows},
            sigma={p.name: p.sigma for p in rows}, verdicts=table)
        store_runs.finish_run(
            conn, run_id, outcome=Outcome.FAIL, reasons=table.reasons, duration_s=900.0,
            result={"errors": {}, "sigma": {}, "iterations": 6, "converged": False,
                    "chi2": 310.0, "dof": 41, "p_value": 1e-12, "consistent": False,
                    "sigma_scale": 2.7, "gyro_bias_mode": "start_window", "noise": noise})
    return run_id


def test_worst_case_certificate_fits_two_a4_pages(engineer, station):
    run_id = _run_with_worst_case_table(station["db"])
    html = engineer.get(f"/runs/{run_id}/certificate").text
    assert len(cells(html, "cert-coefficients")) == 33
    assert len(cells(html, "cert-checks")) == 25
    noise = cells(html, "cert-noise")
    assert noise[0][:4] == ["gyro angle random walk", "0.01", "0.011", "0.012"]
    assert "(upper bound)" in noise[1][0]
    assert "sigmas scaled by 2.7" in html and ">FAIL<" in html
    r = engineer.get(f"/runs/{run_id}/certificate.pdf")
    assert r.status_code == 200
    assert pdf_pages(r.content) <= 2, "the certificate must print on at most two A4 pages"


def test_approval_appears_on_the_certificate(station, users_template):
    db = station["db"]
    run_id = store_light_run(db, "SN-APPROVE-1")
    with app_client(station, "ada") as c:
        assert "not approved" in c.get(f"/runs/{run_id}/certificate").text
        set_id = db.query_one("SELECT id FROM coefficient_sets WHERE run_id = ?",
                              (run_id,))["id"]
        csrf = csrf_of(c, f"/runs/{run_id}")
        assert c.post(f"/runs/{run_id}/coefficients/{set_id}/approve",
                      data={"csrf_token": csrf}).status_code == 200
        html = c.get(f"/runs/{run_id}/certificate").text
    assert re.search(r'id="cert-approver">ada, \d{4}-\d\d-\d\d', html)
    assert "approved by <b>ada</b>" in html


def test_a_run_without_a_result_has_a_page_saying_why(engineer, api, station):
    db = station["db"]
    aborted = store_light_run(db, "SN-ABORT-1", Outcome.ABORTED)
    failed_early = store_light_run(db, "SN-EARLY-1", Outcome.FAIL, coefficients=False)
    with db.write() as conn:
        running = store_runs.create_run(conn, new_run("SN-RUNNING-1"))
        interrupted = store_runs.create_run(conn, new_run("SN-INTERRUPTED-1"))
        store_runs.set_run_status(conn, interrupted, RunStatus.INTERRUPTED)
    for run_id, words in ((aborted, "was aborted by alice (aborted by the operator)"),
                          (failed_early, "ended FAIL before its coefficients were solved"),
                          (running, "is still running"), (interrupted, "was interrupted")):
        for path in (f"/runs/{run_id}/certificate", f"/runs/{run_id}/certificate.pdf"):
            r = engineer.get(path)
            assert r.status_code == 404, path
            assert "No calibration certificate" in r.text and words in r.text, path
        p = api.get(f"/api/v1/runs/{run_id}/certificate")
        assert p.status_code == 404 and p.headers["content-type"].startswith(
            "application/problem+json")
        assert words in p.json()["detail"]
    assert engineer.get("/runs/999999/certificate").status_code == 404
    assert api.get("/api/v1/runs/999999/certificate").json()["detail"] == "there is no run 999999"


def test_without_the_pdf_library_the_answer_says_what_to_install(engineer, api, station,
                                                                  monkeypatch):
    monkeypatch.setitem(sys.modules, "weasyprint", None)  # `import weasyprint` fails
    run_id = station["run_id"]
    r = engineer.get(f"/runs/{run_id}/certificate.pdf")
    assert r.status_code == 503
    assert "cannot make PDF files" in r.text and "make setup" in r.text
    assert f"/runs/{run_id}/certificate" in r.text  # the page still prints
    p = api.get(f"/api/v1/runs/{run_id}/certificate")
    assert p.status_code == 503 and "WeasyPrint" in p.json()["detail"]
    assert engineer.get(f"/runs/{run_id}/certificate").status_code == 200


def test_the_pdf_loads_nothing_from_outside_the_station(station, monkeypatch):
    import app.presenters.pdf as pdf_module

    html = ('<html><head><link rel="stylesheet" href="/static/certificate.css">'
            '<link rel="stylesheet" href="https://cdn.example/x.css">'
            '<link rel="stylesheet" href="/static/../../etc/passwd"></head>'
            '<body><img src="file:///etc/hostname"><p>ok</p></body></html>')
    served: list[str] = []
    make_fetcher = pdf_module._static_fetcher

    def recording_fetcher(static_dir):
        fetcher = make_fetcher(static_dir)
        fetch = fetcher.fetch

        def fetch_and_note(url, headers=None):
            response = fetch(url, headers)  # raises for anything it refuses
            served.append(url)
            return response

        fetcher.fetch = fetch_and_note
        return fetcher

    monkeypatch.setattr(pdf_module, "_static_fetcher", recording_fetcher)
    renderer = pdf_module.PdfRenderer(AppSettings(db_path=station["path"]).static_dir)
    assert pdf_pages(renderer.render(html)) == 1
    assert served == ["http://station.invalid/static/certificate.css"]


def test_verdict_rows_on_the_certificate_keep_their_on_fail(engineer, station):
    """A failed check that asks for approval says so, and the approval section names it."""
    db = station["db"]
    table = VerdictTable(
        tuple(judge_parameter(n, 1e-5, 1e-7, 1e-3, 2e-4) for n in PARAM_NAMES),
        (residual_check(1e-6, 2e-3),
         *[c.__class__(**{**c.__dict__, "on_fail": OnFail.APPROVAL})
           for c in verification_checks({"kxx": 1e-6}, {"kxx": 5e-6})]))
    assert table.awaiting_approval and table.needs_approval and \
        table.checks[1].verdict == Verdict.FAIL
    with db.write() as conn:
        run_id = store_runs.create_run(conn, new_run("SN-APPROVAL-2"))
        store_runs.add_coefficient_set(
            conn, unit_id=store_runs.unit_id(conn, "SN-APPROVAL-2"), run_id=run_id,
            kind="solved", values={}, errors={}, sigma={}, verdicts=table)
        store_runs.finish_run(conn, run_id, outcome=Outcome.FAIL, reasons=table.reasons,
                              duration_s=1.0, result={"iterations": 3})
    html = engineer.get(f"/runs/{run_id}/certificate").text
    assert "FAIL (approval)" in html
    assert "An engineer's approval is required: verification: kxx left 5 ppm" in html
