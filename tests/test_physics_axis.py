"""Fixture axis motion profiles: exact arrival, limits respected, re-planning while moving."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.physics import Axis


def _profile(axis: Axis, t0: float, t1: float, n: int = 20001):
    t = np.linspace(t0, t1, n)
    pos, vel = axis.evaluate(t)
    return t, pos, vel


def _check_limits(t, pos, vel, vmax, amax):
    assert np.all(np.abs(vel) <= vmax * (1 + 1e-12) + 1e-12)
    acc = np.diff(vel) / np.diff(t)
    assert np.all(np.abs(acc) <= amax * (1 + 1e-9) + 1e-9)
    # position is the integral of velocity: the trapezoid rule is exact for piecewise-linear
    # v except in the steps straddling a breakpoint, each off by at most amax h^2
    h = float(np.max(np.diff(t)))
    integ = np.concatenate([[0.0], np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t))])
    assert np.allclose(pos - pos[0], integ, atol=10 * amax * h * h)


def test_trapezoid_reaches_target_exactly():
    ax = Axis(10.0)
    t_end = ax.move_absolute(1.0, 370.0, 30.0, 60.0)
    # 360 deg at 30 deg/s with 0.5 s ramps: 12 s cruise-equivalent + 0.5 s
    assert t_end == pytest.approx(1.0 + 12.5, abs=1e-12)
    st = ax.state(t_end)
    assert st.pos_deg == 370.0 and st.vel_dps == 0.0 and not st.moving
    assert ax.state(t_end + 100).pos_deg == 370.0
    assert ax.state(0.5).pos_deg == 10.0
    t, pos, vel = _profile(ax, 0.0, t_end + 1)
    _check_limits(t, pos, vel, 30.0, 60.0)
    assert vel.max() == pytest.approx(30.0)


def test_triangular_profile_short_move_with_separate_decel():
    ax = Axis()
    t_end = ax.move_relative(0.0, -2.0, 100.0, 10.0, 40.0)
    # peak rate vp: vp^2/(2a) + vp^2/(2d) = 2 -> vp^2 = 2 * 2 * a d / (a + d)
    vp = np.sqrt(4 * 10 * 40 / 50)
    assert t_end == pytest.approx(vp / 10 + vp / 40, rel=1e-12)
    assert ax.state(t_end).pos_deg == -2.0
    t, pos, vel = _profile(ax, 0.0, t_end)
    _check_limits(t, pos, vel, 100.0, 40.0)
    assert -vel.min() == pytest.approx(vp, rel=1e-6)
    assert ax.state(t_end / 2).moving


def test_replan_while_moving_is_continuous_and_arrives():
    ax = Axis()
    ax.move_absolute(0.0, 180.0, 30.0, 60.0)
    s = ax.state(3.0)
    assert s.moving and s.vel_dps == pytest.approx(30.0)
    # reverse while at full speed: brake, overshoot, come back to the new target
    t_end = ax.move_absolute(3.0, 0.0, 20.0, 60.0)
    after = ax.state(3.0)
    assert after.pos_deg == pytest.approx(s.pos_deg, abs=1e-12)
    assert after.vel_dps == pytest.approx(s.vel_dps, abs=1e-12)
    assert ax.state(t_end).pos_deg == 0.0
    t, pos, vel = _profile(ax, 0.0, t_end + 1, 40001)
    _check_limits(t, pos, vel, 30.0, 60.0)
    assert pos.max() > s.pos_deg  # it could not stop instantly
    # a command slower than the current rate first decelerates to the new limit
    ax2 = Axis()
    ax2.move_absolute(0.0, 1000.0, 50.0, 100.0)
    t2 = ax2.move_absolute(5.0, 600.0, 10.0, 100.0)
    t, pos, vel = _profile(ax2, 5.0, t2)
    assert np.all(vel <= 50.0 + 1e-9)
    assert ax2.state(t2).pos_deg == 600.0
    with pytest.raises(ValueError, match="earlier than the previous command"):
        ax2.move_absolute(4.0, 0.0, 10.0, 10.0)


def test_run_at_rate_and_stop():
    ax = Axis()
    ax.run_at_rate(1.0, -45.0, 90.0)
    s = ax.state(10.0)
    assert s.moving and s.vel_dps == -45.0 and s.target_deg is None
    # 0.5 s ramp (11.25 deg) then 8.5 s at 45 deg/s
    assert s.pos_deg == pytest.approx(-(0.5 * 45 * 0.5 + 45 * 8.5), abs=1e-9)
    t_stop = ax.stop(10.0, 30.0)
    assert t_stop == pytest.approx(11.5)
    st = ax.state(t_stop)
    assert not st.moving and st.vel_dps == 0.0
    assert st.pos_deg == pytest.approx(s.pos_deg - 0.5 * 45 * 1.5, abs=1e-9)
    assert st.target_deg == st.pos_deg


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_invalid_limits_are_refused(bad):
    ax = Axis()
    with pytest.raises(ValueError, match="positive"):
        ax.move_absolute(0.0, 10.0, bad, 10.0)
    with pytest.raises(ValueError, match="positive"):
        ax.move_absolute(0.0, 10.0, 10.0, bad)
