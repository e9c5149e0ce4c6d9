"""`srt-station process` as a user runs it: JSON output, table, and bad files."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from station.recording import save_recording
from station.sim.physics.scenario import ScenarioConfig, simulate_run
from station.srt.params import PARAM_NAMES


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "station.cli", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = ScenarioConfig(grade="tactical", seed=5, noise=True, sample_rate_hz=100.0)
    rec, truth = simulate_run(cfg)
    d = tmp_path_factory.mktemp("rec")
    save_recording(d / "good.npz", rec)
    (d / "truth.json").write_text(json.dumps(truth))
    return d / "good.npz"


def test_json_output_is_the_promised_object(good: Path) -> None:
    r = _cli("process", str(good), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["errors"]) == set(PARAM_NAMES) == set(out["sigma"])
    assert set(out["gyro_bias_radps"]) == {"bx", "by", "bz"}
    assert out["iterations"] >= 1 and out["residual_rms_mps2"] > 0
    assert len(out["sequences"]) == 17
    s0 = out["sequences"][0]
    assert {"key", "id", "dA_H_mps2", "down_start_mps2", "down_end_mps2"} <= set(s0)
    assert len(s0["dA_H_mps2"]) == 3
    assert r.stderr == ""  # no progress bar when not on a terminal / with --json


def test_table_with_truth_and_coefficients_round_trip(good: Path, tmp_path: Path) -> None:
    coef = tmp_path / "coef.json"
    r = _cli("process", str(good), "--truth", str(good.parent / "truth.json"),
             "--coefficients-out", str(coef))
    assert r.returncode == 0, r.stderr
    assert "difference from truth" in r.stdout and "kxx" in r.stdout
    # Starting from the solved coefficients gives the same errors of the raw data.
    # (The weighting is evaluated at the starting point, so the two fixed points may differ
    # by a small fraction of the noise.)
    a = json.loads(_cli("process", str(good), "--json").stdout)
    b = json.loads(_cli("process", str(good), "--json", "--coefficients", str(coef)).stdout)
    for n in PARAM_NAMES:
        assert b["errors"][n] == pytest.approx(a["errors"][n], abs=0.05 * a["sigma"][n])


def _rewrite(src: Path, dst: Path, change) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    change(meta, arrays)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(dst, **arrays)
    return dst


def _nan(meta, arrays):
    arrays["s2_dv"] = arrays["s2_dv"].copy()
    arrays["s2_dv"][5, 1] = np.nan


def _inf(meta, arrays):
    arrays["s0_dtheta"] = arrays["s0_dtheta"].copy()
    arrays["s0_dtheta"][9, 0] = np.inf


BAD = {
    "missing array": (lambda m, a: a.pop("s1_dtheta"), "s1_dtheta"),
    "wrong shape": (lambda m, a: a.__setitem__("s0_dv", a["s0_dv"][:, :2]), "s0_dv"),
    "NaN": (_nan, "s2_dv"),
    "inf": (_inf, "s0_dtheta"),
    "unknown axis": (lambda m, a: m["sequences"][3].__setitem__("rotations", [["W", 360.0]]), "W"),
    "inverted window": (lambda m, a: m["sequences"][0].__setitem__(
        "start_window_s", m["sequences"][0]["start_window_s"][::-1]), "inverted"),
    "too short window": (lambda m, a: m["sequences"][0].__setitem__(
        "end_window_s", [m["sequences"][0]["end_window_s"][0],
                         m["sequences"][0]["end_window_s"][0] + 0.02]), "end_window_s"),
    "wrong version": (lambda m, a: m.__setitem__("version", 7), "version"),
    "missing meta field": (lambda m, a: m.pop("site"), "site"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_recording_gives_one_line(case: str, good: Path, tmp_path: Path) -> None:
    change, word = BAD[case]
    bad = _rewrite(good, tmp_path / "bad.npz", change)
    r = _cli("process", str(bad), "--json")
    assert r.returncode != 0
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr and word in lines[0], lines[0]


def test_not_a_zip_and_missing_file(tmp_path: Path) -> None:
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip archive")
    for path in (junk, tmp_path / "absent.npz"):
        r = _cli("process", str(path))
        assert r.returncode != 0
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    # A zip that is not an npz recording
    z = tmp_path / "other.npz"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as f:
        f.writestr("hello.txt", "hi")
    z.write_bytes(buf.getvalue())
    r = _cli("process", str(z))
    assert r.returncode != 0 and "meta" in r.stderr and "Traceback" not in r.stderr


def test_json_carries_the_fit_test_noise_figures_and_observability(good: Path) -> None:
    out = json.loads(_cli("process", str(good), "--json").stdout)
    assert out["converged"] is True and out["stop_reason"].startswith("converged")
    assert isinstance(out["consistent"], bool) and out["dof"] > 0
    assert 0.0 <= out["p_value"] <= 1.0 and out["sigma_scale"] >= 1.0 - 1e-9
    assert out["birge_ratio"] == pytest.approx((out["chi2"] / out["dof"]) ** 0.5)
    assert out["unobservable"] == [] and out["confounded"] == []
    noise = out["noise"]
    for key in ("arw_deg_rt_h", "vrw_mps_rt_h", "gyro_bias_instability_deg_h",
                "accel_bias_instability_ug"):
        assert set(noise[key]) == {"x", "y", "z"}
        assert all(v > 0 for v in noise[key].values())
    truth = json.loads((good.parent / "truth.json").read_text())["noise"]
    for v in noise["arw_deg_rt_h"].values():  # the tactical grade's 0.125 deg/sqrt(h)
        assert v == pytest.approx(truth["arw_rad_per_sqrt_s"] * 180 / 3.141592653589793 * 60,
                                  rel=0.15)


def test_not_converged_prints_the_result_and_exits_non_zero(good: Path) -> None:
    r = _cli("process", str(good), "--json", "--iterations", "1")
    assert r.returncode == 3
    out = json.loads(r.stdout)  # the result is still there, marked
    assert out["converged"] is False and out["stop_reason"].startswith("not converged")
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "not converged" in lines[0] and "Traceback" not in r.stderr


def test_g_sensitivity_from_the_option_and_from_the_profile(good: Path, tmp_path: Path) -> None:
    g_names = {"gxx", "gxy", "gxz", "gyx", "gyy", "gyz", "gzx", "gzy", "gzz"}
    out = json.loads(_cli("process", str(good), "--json", "--g-sensitivity").stdout)
    assert g_names <= set(out["errors"]) and all(out["sigma"][n] > 0 for n in g_names)
    assert out["g_sensitivity"] is True
    assert "g_sensitivity" in out["coefficients"] or all(out["errors"][n] == 0 for n in g_names)
    profile = tmp_path / "p.toml"
    body = (Path(__file__).resolve().parents[1] / "profiles" / "default.toml").read_text()
    profile.write_text(body.replace("[processing]\niterations = 3",
                                    "[processing]\niterations = 3\ng_sensitivity = true"))
    r = _cli("process", str(good), "--json", "--profile", str(profile))
    assert r.returncode == 0, r.stderr
    assert g_names <= set(json.loads(r.stdout)["errors"])


def test_subset_recording_names_what_it_cannot_see(tmp_path: Path) -> None:
    cfg = ScenarioConfig(grade="tactical", seed=3, noise=False, sample_rate_hz=50.0,
                         sequences=("1", "2", "3"))
    rec, _ = simulate_run(cfg)
    save_recording(tmp_path / "s.npz", rec)
    r = _cli("process", str(tmp_path / "s.npz"), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert {"kxxx", "kyyy", "kzzz"} <= set(out["unobservable"])
    assert all(out["sigma"][n] is None for n in out["unobservable"])
    combos = {c["combination"] for c in out["confounded"]}
    assert "kxx + kxxx" in combos
    assert set(out["held_prior_sigma"]) == set(out["unobservable"])
    table = _cli("process", str(tmp_path / "s.npz")).stdout
    assert "only kxx + kxxx is seen" in table and "held at the input coefficients" in table
