"""The optional verification pass: the sequences again with the new coefficients applied."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import load_profile, profile_with
from station.runner.sim import build_sim_station
from station.store import queries
from station.store.db import open_database

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


async def test_verification_pass_leaves_errors_near_zero(tmp_path: Path) -> None:
    db = open_database(tmp_path / "station.db")
    # Short windows keep the test quick; the verification limits are loose accordingly.
    profile = profile_with(load_profile(), **{
        "windows.length_s": 2.0, "verification.enabled": True,
        "verification.groups": {"gyro_scale": {"max_abs": 30.0},
                                "accel_bias": {"max_abs": 60.0}},
    })
    svc = await build_sim_station(db, profile, "navigation", 3, 50.0, sample_rate_hz=200.0)
    async with svc:
        rid = await svc.start_run("SN-VER", "tester")
        out = await svc.wait(rid)
    assert out.outcome == "PASS", out.reasons
    ver = out.result["verification"]
    assert ver["reasons"] == []
    # After compensation the scale factors left are within a few ppm of zero.
    assert max(abs(ver["errors_left"][n]) for n in ("kxx", "kyy", "kzz")) < 30e-6
    with db.read() as conn:
        kinds = {c["kind"]: c for c in queries.coefficient_sets(conn, rid)}
        phases = {(r["phase"], r["status"]) for r in queries.sequence_results(conn, rid)}
    assert set(kinds) == {"solved", "verification"} and kinds["verification"]["passed"] == 1
    assert phases == {("calibration", "ok"), ("verification", "ok")}
    db.close()
