"""Noise figures stored with each run (migration 0008) and trended like coefficients."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from station.config import REPO_ROOT, load_profile, profile_with
from station.sim.physics.scenario import ScenarioConfig
from station.states import Outcome
from station.store import open_database
from station.store import runs as runs_store
from station.store.trends import NOISE_TRENDS, latest_per_unit, unit_series
from tests.stored_runs import new_run, store_simulated_run
from tests.users import page_client

#: A noise limit above a tactical unit's angle random walk (0.125 deg/sqrt(h)): passed.
ARW_LIMIT = 0.5


@pytest.fixture(scope="module")
def stored(tmp_path_factory, users_template):
    path = tmp_path_factory.mktemp("noise-trends") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    profile = profile_with(load_profile(), **{"limits.noise": {"arw_max_deg_rt_h": ARW_LIMIT}})
    ids = [store_simulated_run(
        db, ScenarioConfig(grade="tactical", seed=seed, sample_rate_hz=100.0, window_s=2.0,
                           settle_s=0.5, rate_dps=90.0, accel_dps2=360.0, serial="SN-NT"),
        profile=profile, operator="olga", model="TAC-100", station_name="bench-1",
        software_version="test", config_hash="0" * 64) for seed in (1, 2)]
    yield path, db, ids
    db.close()


def _arw_x(db, run_id: int) -> float:
    result = json.loads(db.query_one("SELECT result FROM runs WHERE id = ?",
                                     (run_id,))["result"])
    return result["noise"]["arw_deg_rt_h"]["x"]


def test_finished_runs_store_their_figures_and_trends_read_them(stored):
    path, db, ids = stored
    rows = db.query("SELECT run_id, figures FROM noise_figures ORDER BY run_id")
    assert [r["run_id"] for r in rows] == ids
    assert "allan" not in json.loads(rows[0]["figures"])  # the curves stay in the result
    unit_id = db.query_one("SELECT id FROM units WHERE serial = 'SN-NT'")["id"]
    with db.read() as conn:
        series = unit_series(conn, unit_id, "arw_x")
        latest = latest_per_unit(conn, "arw_x")
    assert [p.run_id for p in series] == ids
    assert [p.value for p in series] == [_arw_x(db, i) for i in ids]
    assert all(p.sigma is None and p.max_abs == ARW_LIMIT and p.verdict == "pass"
               for p in series)
    assert [p.run_id for p in latest] == [ids[-1]]
    with page_client(path, db, "erik") as c:
        page = c.get("/trends", params={"param": "arw_x", "serial": "SN-NT"})
        assert page.status_code == 200 and "gyro angle random walk, x axis" in page.text
        spec = json.loads(re.search(r'<script type="application/json" id="chart-unit">'
                                    r"(.*?)</script>", page.text, re.S).group(1))
        assert spec["data"][1] == pytest.approx([_arw_x(db, i) for i in ids])
        # One-sided: the limit of each run, no negative line.
        assert [s["label"] for s in spec["series"]] == ["value ±1σ", "limit"]
        assert spec["data"][2] == [ARW_LIMIT, ARW_LIMIT]
        assert c.get("/trends", params={"param": "arw_q"}).status_code == 400
    assert set(NOISE_TRENDS) >= {"arw_x", "vrw_z", "gyro_bi_y", "accel_bi_x"}


def test_migration_fills_in_the_figures_of_runs_finished_before_it(tmp_path: Path):
    old = tmp_path / "migrations"
    old.mkdir()
    for f in (REPO_ROOT / "migrations").glob("*.sql"):
        if f.name < "0008":
            shutil.copy(f, old / f.name)
    path = tmp_path / "station.db"
    db = open_database(path, migrations_dir=old)
    noise = {"arw_deg_rt_h": {"x": 0.1, "y": 0.2, "z": 0.3}, "allan": {"gyro_radps": {}}}
    with db.write() as conn:
        with_noise = runs_store.create_run(conn, new_run("SN-OLD"))
        runs_store.finish_run(conn, with_noise, outcome=Outcome.FAIL, reasons=["x"],
                              duration_s=1.0, result={"errors": {}, "noise": noise})
        without = runs_store.create_run(conn, new_run("SN-OLD"))
        runs_store.finish_run(conn, without, outcome=Outcome.FAIL, reasons=["x"],
                              duration_s=1.0, result={"errors": {}})
    db.close()
    db = open_database(path)
    try:
        rows = db.query("SELECT run_id, figures FROM noise_figures")
        assert [(r["run_id"], json.loads(r["figures"])) for r in rows] == [
            (with_noise, {"arw_deg_rt_h": {"x": 0.1, "y": 0.2, "z": 0.3}})]
    finally:
        db.close()


def test_a_unit_noisier_than_the_profile_allows_fails_with_that_reason(tmp_path: Path):
    db = open_database(tmp_path / "station.db")
    # Below a tactical unit's 0.125 deg/sqrt(h): every axis is above it.
    profile = profile_with(load_profile(), **{"limits.noise": {"arw_max_deg_rt_h": 0.06}})
    try:
        run_id = store_simulated_run(
            db, ScenarioConfig(grade="tactical", seed=3, sample_rate_hz=100.0, window_s=2.0,
                               settle_s=0.5, rate_dps=90.0, accel_dps2=360.0,
                               serial="SN-NOISY"),
            profile=profile, operator="olga")
        run = db.query_one("SELECT outcome, reasons FROM runs WHERE id = ?", (run_id,))
        reasons = json.loads(run["reasons"])
        assert run["outcome"] == "FAIL"
        arw = [r for r in reasons if r.startswith("gyro angle random walk")]
        assert len(arw) == 1 and "exceeds the limit of 0.06 deg/rt(h)" in arw[0], reasons
        table = runs_store.solved_verdicts(db, run_id)
        row = next(c for c in table.checks if c.name == "noise.arw_deg_rt_h")
        assert row.verdict == "fail" and row.value == pytest.approx(max(
            json.loads(db.query_one("SELECT figures FROM noise_figures WHERE run_id = ?",
                                    (run_id,))["figures"])["arw_deg_rt_h"].values()))
    finally:
        db.close()
