"""The unit's noise on its run page: figures per axis and the Allan deviation with its
fitted lines (app/presenters/noise_charts.py), from the result the runner stored."""

from __future__ import annotations

import json
import math
import re
import shutil

import pytest

from app.presenters.noise_charts import allan_charts
from station.store import open_database
from tests.users import page_client
from tests.web_seed import seed_simulated_run


@pytest.fixture(scope="module")
def stored(tmp_path_factory, users_template):
    path = tmp_path_factory.mktemp("noise") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    run_id = seed_simulated_run(db, "SN-NOISE", seed=7)
    result = json.loads(db.query_one("SELECT result FROM runs WHERE id = ?",
                                     (run_id,))["result"])
    yield path, db, run_id, result
    db.close()


def test_allan_charts_draw_the_stored_curve_and_the_lines_fitted_to_it(stored):
    *_, result = stored
    noise = result["noise"]
    gyro, accel = allan_charts(result)
    assert gyro["log"] and gyro["y_label"] == "deg/h" and accel["y_label"] == "ug"
    tau = noise["allan"]["gyro_radps"]["tau_s"]
    assert gyro["data"][0] == tau and len(gyro["series"]) == 9  # 3 measured, 3 x 2 lines
    labels = [s["label"] for s in gyro["series"]]
    for i, a in enumerate("xyz"):
        measured = [v * 180 / math.pi * 3600 for v in noise["allan"]["gyro_radps"]["adev"][a]]
        assert gyro["data"][1 + i] == pytest.approx(measured)
        # The -1/2 line is the angle random walk read at tau = 1 s: 60 ARW deg/h there.
        line = gyro["data"][1 + labels.index(f"{a} ARW {noise['arw_deg_rt_h'][a]:.3g}")]
        assert [v * math.sqrt(t) for v, t in zip(line, tau, strict=True)] == pytest.approx(
            [60.0 * noise["arw_deg_rt_h"][a]] * len(tau))
        # The floor is the minimum of the measured curve (eq. [26]).
        floor = gyro["data"][1 + labels.index(
            f"{a} bias instability {noise['gyro_bias_instability_deg_h'][a]:.3g}")]
        assert floor == pytest.approx([min(measured)] * len(tau))
        # White noise dominates the shortest clusters: the line meets the curve there.
        assert line[0] == pytest.approx(measured[0], rel=0.3)
    assert allan_charts({}) == [] and allan_charts({"noise": None}) == []


def test_run_page_shows_the_noise_section(stored):
    path, db, run_id, result = stored
    with page_client(path, db, "erik") as c:
        html = c.get(f"/runs/{run_id}").text
    assert 'id="section-noise"' in html and 'id="allan-gyro-chart"' in html
    row = re.search(r'<tr id="noise-arw_deg_rt_h">(.*?)</tr>', html, re.S).group(1)
    shown = [float(v) for v in re.findall(r'class="num">([-0-9.e+]+)<', row)]
    assert shown == pytest.approx([result["noise"]["arw_deg_rt_h"][a] for a in "xyz"],
                                  rel=5e-3)
    spec = json.loads(re.search(r'<script type="application/json" id="chart-allan-gyro">'
                                r"(.*?)</script>", html, re.S).group(1))
    assert spec == json.loads(json.dumps(allan_charts(result)[0]))
