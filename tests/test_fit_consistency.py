"""An inconsistent fit is not a PASS (issue 15 item 5): a station told a fixture heading
several degrees off solves a fit whose chi-square the noise cannot explain, and the
profile's `[limits] inconsistent_fit` decides: FAIL, or FAIL until an engineer approves
(the operator panel says which; the approval judges again with the same judge, passes
the run and sends the MES its updated record)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from markupsafe import escape

from app.main import create_app
from app.presenters.panel import panel_view
from app.settings import AppSettings
from station.config import profile_with
from station.runner.sim import DEFAULT_SITE, build_sim_station
from station.store import open_database
from station.store import runs as runs_store
from station.store.tokens import create_token
from station.verdict import OnFail, Verdict
from tests.users import csrf_of, login, page_client
from tests.web_live import short_profile

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

#: The fixture really stands 15 degrees from the heading the station is configured with:
#: the earth-rate rows then disagree with the model by about sin(15 deg) x 15 deg/h x
#: cos(lat), far beyond the gyro noise of a 1 s window of a navigation-grade unit
#: (chi2/dof 5 to 8 seen, against 1 +/- 0.15 for a consistent fit on 95 dof).
TRUE_SITE = replace(DEFAULT_SITE, fixture_heading_deg=DEFAULT_SITE.fixture_heading_deg + 15.0)


async def _run_wrong_heading(db_path: Path, mode: str, operator_page: bool = False):
    """(db, run id, outcome, panel view, the operator's page if asked) of one run."""
    db = open_database(db_path)
    profile = profile_with(short_profile(), **{"limits.inconsistent_fit": mode})
    svc = await build_sim_station(db, profile, "navigation", 5, 50.0, sample_rate_hz=200.0,
                                  true_site=TRUE_SITE)
    page = None
    async with svc:
        rid = await svc.start_run("SN-HEADING", "tester")
        out = await svc.wait(rid)
        panel = panel_view(svc)
        if operator_page:
            with TestClient(create_app(AppSettings(db_path=db_path), station=svc,
                                       db=db)) as c:
                assert login(c, "olga").status_code == 303
                page = c.get("/").text
    return db, rid, out, panel, page


def _fit_row(table):
    return next(c for c in table.checks if c.name == "fit_consistency")


async def test_inconsistent_fit_fails_the_run(tmp_path: Path) -> None:
    db, rid, out, panel, _ = await _run_wrong_heading(tmp_path / "station.db", "fail")
    try:
        assert out.outcome == "FAIL", (out.result["chi2"], out.result["dof"], out.reasons)
        table = runs_store.solved_verdicts(db, rid)
        row = _fit_row(table)
        assert row.verdict == Verdict.FAIL and row.on_fail == OnFail.FAIL
        assert not table.awaiting_approval and row.reason in out.reasons
        assert "inconsistent with the noise model: chi2" in row.reason
        assert out.result["consistent"] is False and out.result["birge_ratio"] > 2.0
        assert panel.outcome == "FAIL" and panel.needs_approval == []
    finally:
        db.close()


async def test_inconsistent_fit_waits_for_an_engineer_who_passes_it(
        tmp_path: Path, users_template: Path) -> None:
    path = tmp_path / "station.db"
    shutil.copyfile(users_template, path)
    db, rid, out, panel, page = await _run_wrong_heading(path, "approval", True)
    try:
        # Not a PASS: FAIL on the panel as "needs engineer approval", with the reason.
        assert out.outcome == "FAIL", (out.result["chi2"], out.result["dof"], out.reasons)
        table = runs_store.solved_verdicts(db, rid)
        row = _fit_row(table)
        assert row.verdict == Verdict.FAIL and row.on_fail == OnFail.APPROVAL
        assert table.awaiting_approval and table.passed is False
        assert out.reasons == [row.reason] and "engineer's approval" in row.reason
        assert panel.needs_approval == [row.reason]
        assert 'id="result">NEEDS ENGINEER APPROVAL<' in page
        assert str(escape(row.reason)) in page
        sent = db.query("SELECT payload FROM outbox WHERE run_id = ? AND destination = "
                            "'mes' ORDER BY id", (rid,))
        assert [json.loads(r["payload"])["outcome"] for r in sent] == ["FAIL"]
        assert json.loads(sent[0]["payload"])["coefficient_set"]["awaiting_approval"] is True

        _, secret = create_token(db, "mes")
        with page_client(path, db, "erik") as c:
            page = c.get(f"/runs/{rid}").text
            assert 'id="summary-approval"' in page and 'id="approve"' in page
            # The size of the inconsistency, on the page and in the API.
            birge, scale = out.result["birge_ratio"], out.result["sigma_scale"]
            assert f'id="summary-birge">{birge:.3g}<' in page
            assert f'id="summary-sigma-scale">{scale:.3g}<' in page
            api = c.get(f"/api/v1/runs/{rid}", headers={"Authorization": f"Bearer {secret}"})
            fit = api.json()["fit"]
            assert fit["consistent"] is False and fit["birge_ratio"] == pytest.approx(birge)
            assert fit["chi2_per_dof"] == pytest.approx(birge ** 2)
            assert fit["sigma_scale"] == pytest.approx(scale) and scale > 1.0
            set_id = db.query_one("SELECT id FROM coefficient_sets WHERE run_id = ? AND "
                                  "kind = 'solved'", (rid,))["id"]
            assert "FAIL · needs an engineer's approval</td>" in page
            r = c.post(f"/runs/{rid}/coefficients/{set_id}/approve",
                       data={"csrf_token": csrf_of(c, f"/runs/{rid}")})
            assert r.status_code == 200 and "approved by erik" in r.text
            assert "FAIL · approved by erik</td>" in r.text  # the row keeps its failure

        # The approval judged again: the row keeps its failure and names the approver.
        approved = runs_store.solved_verdicts(db, rid)
        row = _fit_row(approved)
        assert row.verdict == Verdict.FAIL and row.approved_by == "erik"
        assert approved.passed is True and approved.reasons == []
        assert approved.parameters == table.parameters
        run = db.query_one("SELECT outcome, reasons FROM runs WHERE id = ?", (rid,))
        assert run["outcome"] == "PASS" and json.loads(run["reasons"]) == []
        sent = db.query("SELECT payload FROM outbox WHERE run_id = ? AND destination = "
                            "'mes' ORDER BY id", (rid,))
        last = json.loads(sent[-1]["payload"])
        assert len(sent) == 2 and last["outcome"] == "PASS"
        assert last["coefficient_set"]["approved_by"] == "erik"
        assert last["coefficient_set"]["passed"] is True
    finally:
        db.close()
