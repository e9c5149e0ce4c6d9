"""Trend charts fit the data: a unit's runs as a time series with sigma bars, across units
points while they are few and a histogram when many, the limits of each run drawn."""

from __future__ import annotations

import json
import re
import shutil

import pytest

from app.presenters.trend_charts import MAX_POINTS, epoch_s
from station.config import load_profile, profile_with
from station.store import open_database
from station.store import runs as store_runs
from station.store.trends import latest_per_unit, unit_series
from tests.stored_runs import store_judged_run
from tests.users import page_client


@pytest.fixture
def station(tmp_path, users_template):
    path = tmp_path / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    with page_client(path, db, "erik") as c:
        yield db, c
    db.close()


def chart(html: str, element_id: str) -> dict:
    m = re.search(rf'<script type="application/json" id="{element_id}">(.*?)</script>', html,
                  re.S)
    assert m, element_id
    return json.loads(m.group(1))


def test_one_unit_is_points_with_sigma_bars_and_its_limits_over_time(station):
    db, c = station
    # Two runs under the default limits (5000 ppm), a third after a profile change to
    # 4000 ppm: the limit line steps where the runs' limits changed.
    tighter = profile_with(load_profile(), **{"profile.version": 2,
                                              "limits.groups.gyro_scale.max_abs": 4000})
    store_judged_run(db, "SN-T1", 1.2e-3, 3e-5, started_at="2026-11-02T08:00:00.000Z")
    store_judged_run(db, "SN-T1", 1.5e-3, 2e-5, started_at="2026-11-01T08:00:00.000Z")
    store_judged_run(db, "SN-T1", 4.5e-3, 4e-5, started_at="2026-11-05T08:00:00.000Z",
                     profile=tighter)
    html = c.get("/trends", params={"param": "kxx", "serial": "SN-T1"}).text
    spec = chart(html, "chart-unit")
    assert spec["kind"] == "points" and spec["time"] is True
    xs, ys, lim, neg = spec["data"]
    assert xs == sorted(xs) and xs[0] == epoch_s("2026-11-01T08:00:00.000Z")
    assert ys == pytest.approx([1500.0, 1200.0, 4500.0])
    assert spec["series"][0]["err"] == pytest.approx([20.0, 30.0, 40.0])
    assert lim == pytest.approx([5000.0, 5000.0, 4000.0]) and neg == [-v for v in lim]
    assert [s["label"] for s in spec["series"]] == ["value ±1σ", "limit", "−limit"]
    lo, hi = spec["y_range"]
    assert lo <= -5000 and hi >= 5000  # the limits and every bar are in view
    # The last run failed its (tighter) limit, as its stored verdict says.
    rows = html.split('id="unit-series"')[1].split("</table>")[0]
    assert re.findall(r"<td>(PASS|FAIL)</td></tr>", rows) == ["PASS", "PASS", "FAIL"]
    # One unit across units: a point, not a bar across the whole axis.
    across = chart(html, "chart-across")
    assert across["kind"] == "points" and len(across["data"][0]) == 1
    assert 'data-kind="points"' in html


def test_many_units_make_a_histogram_with_the_limits(station):
    db, c = station
    n = MAX_POINTS + 10
    for i in range(n):
        value = (-1) ** i * (i * 100e-6)  # up to 3.9e-3: near enough to show the limits
        store_judged_run(db, f"SN-H{i:03d}", value, 1e-5,
                         started_at=f"2026-11-{1 + i % 28:02d}T10:{i % 60:02d}:00.000Z")
    html = c.get("/trends", params={"param": "kxx"}).text
    spec = chart(html, "chart-across")
    assert spec["kind"] == "histogram" and 'data-kind="histogram"' in html
    centers, counts = spec["data"]
    assert sum(counts) == n and len(centers) == len(counts) >= 3
    assert [line["value"] for line in spec["lines_x"]] == [5000.0, -5000.0]
    lo, hi = spec["x_range"]
    assert lo <= -5000 <= 5000 <= hi
    assert f"{n} units" in html and 'id="across-units"' not in html


def test_limits_far_beyond_the_values_are_named_not_drawn(station):
    db, c = station
    for i in range(3):
        store_judged_run(db, f"SN-F{i}", 20e-6 * (i + 1), 1e-6,
                         started_at=f"2026-11-0{i + 1}T10:00:00.000Z")
    spec = chart(c.get("/trends", params={"param": "kxx"}).text, "chart-across")
    assert len(spec["series"]) == 1  # no limit lines squeezing 60 ppm against ±5000
    assert spec["note"] == ("limit ±5000 is beyond this scale: the largest |value| uses "
                            "1.2 % of it")


def test_series_read_the_stored_verdict_rows(station):
    db, _ = station
    run_id = store_judged_run(db, "SN-R1", 6e-3, 1e-5, started_at="2026-11-01T00:00:00.000Z")
    with db.read() as conn:
        (point,) = unit_series(conn, store_runs.unit_id(conn, "SN-R1"), "kxx")
        latest = {p.serial: p for p in latest_per_unit(conn, "kxx")}
    assert point.run_id == run_id and point.verdict == "fail"
    assert (point.value, point.sigma, point.max_abs) == pytest.approx((6e-3, 1e-5, 5e-3))
    assert latest["SN-R1"] == point
    # A set stored before verdicts were: its values, no limits, no verdict.
    with db.write() as conn:
        conn.execute("UPDATE coefficient_sets SET verdicts = NULL WHERE run_id = ?",
                     (run_id,))
    with db.read() as conn:
        (legacy,) = unit_series(conn, store_runs.unit_id(conn, "SN-R1"), "kxx")
    assert legacy.value == pytest.approx(6e-3) and legacy.max_abs is None
    assert legacy.verdict is None


def test_the_fast_read_for_many_units_gives_the_same_points(station):
    db, _ = station
    tighter = profile_with(load_profile(), **{"profile.version": 2,
                                              "limits.groups.gyro_scale.max_abs": 4000})
    for i in range(6):
        store_judged_run(db, f"SN-Q{i}", 1e-4 * i, 1e-6, profile=tighter if i % 2 else None,
                         started_at=f"2026-11-0{i + 1}T10:00:00.000Z")
    with db.read() as conn:
        full = latest_per_unit(conn, "kxx")
        fast = latest_per_unit(conn, "kxx", verdicts=False)
    assert [p.max_abs for p in fast] == pytest.approx([5e-3, 4e-3] * 3)
    assert [p.__class__(**{**p.__dict__, "verdict": None}) for p in full] == fast
