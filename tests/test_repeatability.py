"""Repeatability (issue 10 item 6): the same simulated unit calibrated K times
(`calibrate --sim --repeat K`: same truth, new noise each run), and per parameter the
spread across the runs against the mean reported sigma, computed once
(station/repeatability.py) and shown by the unit's page and the API alike."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import pytest

from station.cli import main
from station.config import REPO_ROOT, load_profile
from station.repeatability import ratio_tolerance, repeatability
from station.runner.context import processing_options
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.pipeline import SequenceData, process
from station.store import open_database
from station.store import runs as runs_store
from station.store.tokens import create_token
from station.verdict import VerdictTable, judge, judge_parameter
from tests.users import page_client

#: Runs of the offline honesty check (simulated and processed, no runner).
K = 5
#: Runs by the runner through `calibrate --sim --repeat`: the command, store, API and page
#: are the point there; two runs make a spread of every parameter.
K_RUNNER = 2
#: The default profile made quick: 1 s windows and fast moves (about 10 s a run at x50).
SHORT = {"length_s = 10.0 ": "length_s = 1.0 ", "settle_s = 1.0 ": "settle_s = 0.2 ",
         "rate_dps = 30.0 ": "rate_dps = 90.0 ", "acc_dps2 = 60.0": "acc_dps2 = 360.0",
         "travel_rate_dps = 60.0 ": "travel_rate_dps = 180.0 ",
         "travel_acc_dps2 = 120.0": "travel_acc_dps2 = 720.0",
         "\nwindow_s = 0.5 ": "\nwindow_s = 0.2 "}


def _table(values: dict[str, tuple[float, float | None]]) -> VerdictTable:
    return VerdictTable(tuple(judge_parameter(n, v, s, None, None)
                              for n, (v, s) in values.items()))


def test_spread_mean_sigma_and_ratio_of_a_few_runs():
    runs = [(1, _table({"kxx": (10e-6, 2e-6), "lx": (1e-4, None)})),
            (2, _table({"kxx": (14e-6, 4e-6), "lx": (2e-4, None)})),
            (3, _table({"kxx": (12e-6, 3e-6), "lx": (3e-4, None)}))]
    rep = repeatability(runs)
    kxx = rep.parameter("kxx")
    assert kxx.n == 3 and kxx.mean == pytest.approx(12e-6)
    assert kxx.std == pytest.approx(2e-6) and kxx.mean_sigma == pytest.approx(3e-6)
    assert kxx.ratio == pytest.approx(2 / 3) and kxx.ratio_tolerance == pytest.approx(1.0)
    assert kxx.honest is True and kxx.display_unit == "ppm"
    lx = rep.parameter("lx")  # never observable: no spread to compare
    assert lx.n == 0 and lx.ratio is None and lx.honest is None
    assert rep.as_dict()["runs"] == [1, 2, 3]
    with pytest.raises(ValueError, match="at least 2 runs"):
        repeatability(runs[:1])
    assert ratio_tolerance(9) == pytest.approx(0.5)


def _short_profile_text() -> str:
    profile = (REPO_ROOT / "profiles" / "default.toml").read_text()
    for a, b in SHORT.items():
        assert a in profile
        profile = profile.replace(a, b)
    return profile


def _assert_pooled_ratio_honest(rep: dict, k: int) -> None:
    ratios = [p["ratio"] for p in rep["parameters"] if p["ratio"] is not None]
    assert len(ratios) == 24 and all(p["n"] == k for p in rep["parameters"])
    # Honest sigmas: (K - 1) ratio^2 of each parameter is chi-square with K - 1 degrees of
    # freedom, so the mean of P of them is 1 within sqrt(2 / (P (K - 1))) and its square
    # root, the pooled ratio, within 1 / sqrt(2 P (K - 1)). The parameters are not all
    # independent (the design couples some in pairs), so P counts half of them; 3 sigma.
    pooled = math.sqrt(sum(r * r for r in ratios) / len(ratios))
    tolerance = 3.0 / math.sqrt(2.0 * (len(ratios) / 2) * (k - 1))
    assert abs(pooled - 1.0) < tolerance, (pooled, tolerance, ratios)


@pytest.mark.slow
def test_repeated_unit_has_honest_sigmas(tmp_path: Path) -> None:
    """What `--repeat K` measures, offline: one simulated unit (the truth of the CLI test's
    grade and seed) recorded K times with new noise on the short profile's timing and
    rate, each recording processed with the profile's settings and judged, the
    repeatability of the K verdict tables: the pooled ratio is 1 within its tolerance."""
    (tmp_path / "short.toml").write_text(_short_profile_text())
    profile = load_profile(tmp_path / "short.toml")
    timing = {"sample_rate_hz": 200.0, "window_s": profile.window_s,
              "settle_s": profile.settle_s, "rate_dps": profile.rate_dps,
              "accel_dps2": profile.acc_dps2}
    first = ScenarioConfig(grade="tactical", seed=4, **timing)
    unit = first.unit()
    tables = []
    for k in range(K):
        cfg = ScenarioConfig(grade="tactical", seed=100 + k, errors=unit.errors,
                             gyro_bias_radps=tuple(unit.gyro_bias_radps),
                             imperfections=first.fixture_imperfections(), **timing)
        rec, truth = simulate_run(cfg)
        assert truth["errors"] == pytest.approx(unit.errors)  # same truth, new noise
        data = [SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s,
                             s.end_window_s, s.rate_dps) for s in rec.sequences]
        tables.append((k + 1, judge(profile, process(data, rec.site,
                                                     processing_options(profile)))))
    rep = repeatability(tables).as_dict()
    assert len({p["mean"] for p in rep["parameters"]}) > 1
    _assert_pooled_ratio_honest(rep, K)


@pytest.mark.slow
@pytest.mark.calibration
@pytest.mark.timeout(400)
def test_repeated_unit_on_the_page_and_in_the_api(
        tmp_path: Path, users_template: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "short.toml").write_text(_short_profile_text())
    path = tmp_path / "station.db"
    shutil.copyfile(users_template, path)
    main(["calibrate", "--sim", "--serial", "SN-REP", "--grade", "tactical", "--seed", "4",
          "--repeat", str(K_RUNNER), "--rate", "200", "--profile",
          str(tmp_path / "short.toml"), "--db", str(path), "--json"])
    out = json.loads(capsys.readouterr().out)
    k = K_RUNNER
    assert len(out["runs"]) == k and len({r["run_id"] for r in out["runs"]}) == k
    # Same truth, new noise: the values differ from run to run.
    assert len({r["errors"]["kxx"] for r in out["runs"]}) == k
    rep = out["repeatability"]
    ratios = [p["ratio"] for p in rep["parameters"] if p["ratio"] is not None]
    assert len(ratios) == 24 and all(p["n"] == k for p in rep["parameters"])

    db = open_database(path)
    try:
        ids = [r["run_id"] for r in out["runs"]]
        # The one computation: the API and the page give the stored tables' spread.
        with db.read() as conn:
            tables = runs_store.unit_solved_tables(conn, "SN-REP", ids)
        assert repeatability(tables).as_dict() == rep
        _, secret = create_token(db, "mes")
        with page_client(path, db, "erik") as c:
            auth = {"Authorization": f"Bearer {secret}"}
            api = c.get("/api/v1/units/SN-REP/repeatability",
                        params={"runs": ",".join(map(str, ids))}, headers=auth)
            assert api.status_code == 200 and api.json() == rep
            for bad, status, says in (("1", 422, "runs"), ("x,2", 422, "runs"),
                                      ("0,1", 422, "runs"),
                                      (f"{ids[0]},{ids[0]}", 409, "selected twice"),
                                      (f"{ids[0]},999", 404, "not a run of unit SN-REP")):
                r = c.get("/api/v1/units/SN-REP/repeatability", params={"runs": bad},
                          headers=auth)
                assert r.status_code == status and \
                    r.headers["content-type"] == "application/problem+json"
                assert says in r.json()["detail"], r.json()
            r = c.get("/api/v1/units/NOPE/repeatability", params={"runs": "1,2"},
                      headers=auth)
            assert r.status_code == 404
            assert c.get("/api/v1/units/SN-REP/repeatability",
                         params={"runs": "1,2"}).status_code == 401

            history = c.get("/units/SN-REP").text
            assert 'id="repeatability-runs"' in history
            page = c.get("/units/SN-REP/repeatability", params=[("run", i) for i in ids])
            assert page.status_code == 200
            row = re.search(r'<tr id="rep-kxx">(.*?)</tr>', page.text, re.S).group(1)
            kxx = next(p for p in rep["parameters"] if p["name"] == "kxx")
            assert re.search(r'class="num ratio">([-0-9.e+]+)<', row).group(1) == \
                f"{kxx['ratio']:.3g}"
            bad = c.get("/units/SN-REP/repeatability", params=[("run", ids[0])])
            assert bad.status_code == 400 and "at least two runs" in bad.text
    finally:
        db.close()
