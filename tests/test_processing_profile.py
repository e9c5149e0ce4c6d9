"""The product profile's [processing] settings of the computation (issue 10)."""

from __future__ import annotations

import numpy as np
import pytest

from station.config import ConfigError, load_profile, profile_from_dict
from station.runner.context import processing_options
from station.srt.params import DEG_H_G, GROUP_OF


def _body() -> dict:
    return load_profile().as_dict()


def test_defaults_hold_an_unseen_parameter_within_the_profile_limits() -> None:
    p = load_profile()
    opts = processing_options(p)
    assert opts.g_sensitivity is False and opts.gyro_bias == "drift" and opts.birge is True
    assert opts.max_iterations == p.iterations
    assert opts.measure.averaging == p.averaging
    # uniform within +/- max_abs: sigma = max_abs / sqrt(3)
    assert opts.held_prior_sigma["kxxx"] == pytest.approx(2000e-6 / np.sqrt(3.0))
    assert opts.held_prior_sigma["lx"] == pytest.approx(p.limits["lx"].max_abs / np.sqrt(3.0))
    assert "gxx" not in opts.held_prior_sigma  # no limit: the computation's own default


def test_processing_settings_are_read() -> None:
    body = _body()
    body["processing"].update({"g_sensitivity": True, "gyro_bias": "start_window",
                               "birge": False,
                               "held_prior": {"gyro_asym": 300.0, "gyro_gsens": 20.0}})
    opts = processing_options(profile_from_dict(body))
    assert opts.g_sensitivity and opts.gyro_bias == "start_window" and not opts.birge
    assert opts.held_prior_sigma["kyyy"] == pytest.approx(300e-6)
    assert opts.held_prior_sigma["gzz"] == pytest.approx(20.0 * DEG_H_G)


def test_g_sensitivity_limits_are_accepted() -> None:
    body = _body()
    body["limits"]["groups"]["gyro_gsens"] = {"max_abs": 50.0, "max_sigma": 1.0}
    p = profile_from_dict(body)
    assert p.limits["gxy"].max_abs == pytest.approx(50.0 * GROUP_OF["gxy"].display_scale)


@pytest.mark.parametrize(("change", "message"), [
    (lambda b: b["processing"].update(gyro_bias="sometimes"), "processing.gyro_bias"),
    (lambda b: b["processing"].update(g_sensitivity="yes"), "processing.g_sensitivity"),
    (lambda b: b["processing"].update(held_prior={"gyro_spin": 1.0}), "gyro_spin"),
    (lambda b: b["processing"].update(held_prior={"gyro_asym": -1.0}), "gyro_asym"),
])
def test_processing_mistakes_are_named(change, message: str) -> None:
    body = _body()
    change(body)
    with pytest.raises(ConfigError, match=message):
        profile_from_dict(body, "profiles/x.toml")
