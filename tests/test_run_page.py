"""The run page: a summary at the top, readable per-sequence quality, collapsing sections.

On a real SQLite file holding a simulated run stored as the runner stores it, and runs
with the breaks a line meets (IMU gaps, fixture retries, a repeated sequence).
"""

from __future__ import annotations

import json
import re
import shutil

import pytest

from app.presenters.quality import RESIDUAL_WARN_SIGMA, TILT_WARN_RAD, sequence_quality
from station.states import Outcome, Phase, SequenceStatus
from station.store import events as store_events
from station.store import open_database
from station.store import runs as store_runs
from station.store.data_quality import run_data_quality
from tests.stored_runs import new_run
from tests.users import page_client
from tests.web_seed import seed_simulated_run


@pytest.fixture(scope="module")
def station_db(tmp_path_factory, users_template):
    path = tmp_path_factory.mktemp("runpage") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    run_id = seed_simulated_run(db, "SN-0101", seed=5)
    yield path, db, run_id
    db.close()


@pytest.fixture
def engineer(station_db):
    path, db, _ = station_db
    with page_client(path, db, "erik") as c:
        yield c


def text(html: str) -> str:
    return " ".join(re.sub(r"<[^>]+>", " ", html).split())


def section(html: str, element_id: str) -> str:
    """The element with that id up to the end of the next top-level section."""
    start = html.index(f'id="{element_id}"')
    ends = [i for i in (html.find('<details class="section"', start + 1),
                        html.find("</main>", start)) if i > 0]
    return html[start:min(ends)]


def test_summary_names_result_closest_limit_fit_and_data_quality(engineer, station_db):
    _, db, run_id = station_db
    html = engineer.get(f"/runs/{run_id}").text
    summary = text(section(html, "run-summary"))
    run = db.query_one("SELECT outcome, result FROM runs WHERE id = ?", (run_id,))
    assert re.search(rf'id="summary-outcome">{run["outcome"]}</span>', html)
    # The parameter that uses the largest fraction of its |value| limit, from the stored
    # table: recomputed here from the stored rows, compared with what the page says.
    table = store_runs.solved_verdicts(db, run_id)
    worst = max((p for p in table.parameters if p.max_abs),
                key=lambda p: abs(p.value) / p.max_abs)
    percent = round(100 * abs(worst.value) / worst.max_abs)
    assert f"{worst.name} |value|" in summary and f"{percent} % of the limit" in summary
    worst_sigma = max((p for p in table.parameters if p.max_sigma),
                      key=lambda p: p.sigma / p.max_sigma)
    assert f"{worst_sigma.name} sigma" in summary
    result = json.loads(run["result"])
    assert f"χ²/dof {result['chi2'] / result['dof']:.3g}" in summary
    assert f"on {result['dof']})" in summary
    assert ("consistent with the noise" if result["consistent"]
            else "inconsistent with the noise") in summary
    assert "clean · IMU 0 samples missing, 0 CRC errors · fixture 0 retries" in summary
    assert "17 attempts at 17 sequences" in summary
    # It comes first: before the coefficients.
    assert html.index('id="run-summary"') < html.index('id="coefficients"')


def test_sections_collapse_and_are_partials(engineer, station_db):
    _, _, run_id = station_db
    html = engineer.get(f"/runs/{run_id}").text
    for name in ("facts", "coefficients", "residuals", "sequences", "raw", "reprocess",
                 "events"):
        assert re.search(rf'<details class="section" id="section-{name}"[^>]*>\s*<summary>',
                         html), name
    assert f'href="/runs/{run_id}/certificate"' in html


def test_sequence_quality_is_readable_with_marks_and_details(engineer, station_db):
    _, db, run_id = station_db
    html = engineer.get(f"/runs/{run_id}").text
    seqs = section(html, "section-sequences")
    # No raw dictionaries any more: figures with their units, the rest in <details>.
    assert "start_window={" not in seqs and "max_rate_dps" not in seqs
    rows = seqs.split("<tr data-attempt=")[1:]
    assert len(rows) == 17
    for row in rows:
        assert "✓ ok" in row or "⚠ warning" in row
        assert re.search(r"start window still: rate [\d.e-]+ °/s, spread [\d.e-]+ mm/s²", row)
        assert "fit residual:" in row and " σ " in row and "tilt from nominal:" in row
        assert "<details><summary>all figures</summary>" in row
        assert "gyro noise per sample (x, y, z)" in row and "°/h" in row
    # Each mark agrees with the figures: a row is a warning exactly when one figure is.
    result = json.loads(db.query_one("SELECT result FROM runs WHERE id = ?",
                                     (run_id,))["result"])
    by_key = {s["key"]: s for s in result["sequences"]}
    attempts = db.query("SELECT * FROM sequence_results WHERE run_id = ? ORDER BY position",
                        (run_id,))
    for row, a in zip(rows, attempts, strict=True):
        r = by_key[a["seq_key"]]
        worst = max(abs(x) / s for x, s in zip(r["residual_mps2"], r["sigma_mps2"],
                                                 strict=True))
        tilt = json.loads(a["quality"])["measure"]["tilt_from_nominal_rad"]
        expect = worst > RESIDUAL_WARN_SIGMA or tilt > TILT_WARN_RAD
        assert ("⚠ warning" in row) == expect, (a["seq_key"], worst, tilt)


def test_quality_marks_what_deserves_a_warning():
    still = {"still": True, "max_rate_dps": 0.004, "accel_spread_mps2": 3e-4, "samples": 200}
    moved = {**still, "still": False, "max_rate_dps": 0.09}
    attempt = {"quality": {"start_window": still, "end_window": moved, "samples": 1000,
                           "measure": {"sample_interval_s": 0.001,
                                       "tilt_from_nominal_rad": 0.03,
                                       "gyro_noise_radps": [1e-4, 2e-4, 3e-4],
                                       "new_figure_m": 1.5}}}
    residual = {"residual_mps2": [1e-5, -5e-5, 0.0, 0.0],
                "sigma_mps2": [1e-5, 1e-5, 1e-5, 1e-5]}
    q = sequence_quality(attempt, residual=residual,
                         stillness={"max_rate_dps": 0.05, "max_accel_std_mps2": 0.02})
    assert q.mark == "warning"
    marks = {f.label: f.ok for f in q.figures}
    assert marks == {"start window still": True, "end window still": False, "samples": None,
                     "fit residual": False, "tilt from nominal": False}
    by_label = {f.label: f for f in q.figures}
    assert by_label["samples"].text == "1000 (1.0 s at 1000 Hz)"
    assert by_label["fit residual"].text.startswith("5 σ")
    assert by_label["tilt from nominal"].text == "30 mrad"
    assert by_label["end window still"].hint == "limits 0.05 °/s, 20 mm/s²"
    assert by_label["end window still"].note == (
        "the unit moved during the end window (limits 0.05 °/s, 20 mm/s²)")
    details = dict(q.details)
    assert details["gyro noise per sample (x, y, z)"] == "0.00573, 0.0115, 0.0172 °/s"
    assert details["new figure m"] == "1.5"  # a figure this page does not know: as stored
    clean = sequence_quality({"quality": {"start_window": still, "end_window": still,
                                          "measure": {"tilt_from_nominal_rad": 0.001}}},
                             residual={"residual_mps2": [1e-5], "sigma_mps2": [1e-5]})
    assert clean.mark == "ok" and not clean.warnings


def _run_with_breaks(db) -> int:
    """A finished run as the runner would have stored one that met IMU gaps, fixture
    retries and a sequence repeated twice before it completed."""
    with db.write() as conn:
        run_id = store_runs.create_run(conn, new_run("SN-BREAKS-1"))
        for attempt, status, reason in ((1, SequenceStatus.FAILED,
                                         "IMU data broken inside the sequence: 12 samples "
                                         "missing, 1 CRC errors (first at sample 5000)"),
                                        (2, SequenceStatus.FAILED,
                                         "motion during the start window: rate 0.09 deg/s"),
                                        (3, SequenceStatus.OK, None)):
            rid = store_runs.start_sequence(conn, run_id, phase=Phase.CALIBRATION,
                                            seq_key="s0", seq_id="1", position=0,
                                            attempt=attempt, spec={})
            store_runs.end_sequence(conn, rid, status=status, failure_reason=reason)
        rid = store_runs.start_sequence(conn, run_id, phase=Phase.CALIBRATION, seq_key="s1",
                                        seq_id="2", position=1, attempt=1, spec={})
        store_runs.end_sequence(conn, rid, status=SequenceStatus.OK)
        for missing, crc, reopened in ((12, 1, False), (0, 3, False), (40, 0, True)):
            store_events.add_event(conn, run_id=run_id, kind="imu", level="warning",
                                   message="IMU data broken", data={
                                       "missing": missing, "crc_errors": crc,
                                       "reconnected": reopened, "first_index": 1})
        for _ in range(2):
            store_events.add_event(conn, run_id=run_id, kind="fixture", level="warning",
                                   message="fixture link: no answer; retry 1 of 3",
                                   data={"link_event": "retry", "attempt": 1})
        store_events.add_event(conn, run_id=run_id, kind="fixture", level="warning",
                               message="inner axis accepted", data={"link_event": "settle"})
        store_events.add_event(conn, run_id=run_id, kind="fixture", message="fixture homed",
                               data={"device_id": 7, "firmware_version": "1.2",
                                     "map_version": 1})
        store_runs.finish_run(conn, run_id, outcome=Outcome.FAIL, duration_s=10.0,
                              reasons=["too few sequences"])
    return run_id


def test_data_quality_counts_breaks_retries_and_repeats(engineer, station_db):
    _, db, _ = station_db
    run_id = _run_with_breaks(db)
    with db.read() as conn:
        q = run_data_quality(conn, run_id)
    assert (q.imu_missing, q.imu_crc_errors, q.imu_reopened) == (52, 4, 1)
    assert (q.fixture_retries, q.fixture_settle_accepts) == (2, 1)
    assert (q.sequences, q.attempts, q.retries) == (2, 4, 2) and not q.clean
    (rep,) = q.repeated
    assert (rep.key, rep.seq_id, rep.attempts, rep.completed) == ("s0", "1", 3, True)
    assert rep.failures[1] == "motion during the start window: rate 0.09 deg/s"
    summary = text(section(engineer.get(f"/runs/{run_id}").text, "run-summary"))
    assert ("breaks seen · IMU 52 samples missing, 4 CRC errors, link re-opened 1× · "
            "fixture 2 retries, 1 moves accepted on their final error · 4 attempts at 2 "
            "sequences, repeated: s0 (seq. 1) 3×: IMU data broken inside the sequence") \
        in summary
    assert "no solution" in summary and "too few sequences" in summary


def test_run_page_links_the_sibling_units_of_its_fixture_run(engineer, station_db):
    # Issue 13: the runs of one fixture run (migration 0007) link one another, and the
    # MES record names the fixture run with every unit on it.
    from dataclasses import replace

    from station.mes.records import run_record
    from tests.stored_runs import SITE

    _, db, single = station_db
    with db.write() as conn:
        fid = store_runs.create_fixture_run(conn, "station-1", SITE, 3)
        ids = [store_runs.create_run(conn, replace(new_run(serial), fixture_run_id=fid,
                                                   slot=slot))
               for serial, slot in (("SN-S1", 1), ("SN-S3", 3))]
        store_runs.finish_run(conn, ids[1], outcome=Outcome.ABORTED, reasons=["lost the IMU"],
                              duration_s=1.0, aborted_by="imu")
    html = engineer.get(f"/runs/{ids[0]}").text
    facts = text(section(html, "fixture-run"))
    assert f"Fixture run {fid}, slot 1" in facts
    assert re.search(rf'<a href="/runs/{ids[1]}" class="sibling-run">slot 3 SN-S3</a>', html)
    assert "ABORTED" in facts
    # A run without a fixture run has no such row.
    assert 'id="fixture-run"' not in engineer.get(f"/runs/{single}").text
    with db.read() as conn:
        link = run_record(conn, ids[1])["fixture_run"]
        assert run_record(conn, single)["fixture_run"] is None
    assert link == {"id": fid, "slot": 3, "slots": 3, "runs": [
        {"run_id": ids[0], "slot": 1, "serial": "SN-S1"},
        {"run_id": ids[1], "slot": 3, "serial": "SN-S3"}]}
