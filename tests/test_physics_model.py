"""Truth kinematics and the sensor model of the physics simulator."""

from __future__ import annotations

import numpy as np
import pytest

from station.sim.clock import SimClock
from station.sim.physics import (
    GRADES,
    FixtureImperfections,
    FixtureTruth,
    ImuErrors,
    NoiseModel,
    NoiseStream,
    PhysicsModel,
    log_rotation,
    random_unit,
)
from station.srt.earth import EARTH_RATE, Site
from station.srt.params import PARAM_NAMES, ErrorMatrices
from station.srt.rotation import exp_so3

SITE = Site(latitude_deg=45.0, height_m=100.0, fixture_heading_deg=30.0)


def _model(unit=None, noise=None, imperfections=None, rate=1000.0, seed=3):
    fixture = FixtureTruth.for_site(SITE, imperfections)
    return PhysicsModel(SITE, unit or ImuErrors(), noise, fixture, rate, seed)


def _chain(dtheta: np.ndarray) -> np.ndarray:
    c = np.eye(3)
    for d in exp_so3(dtheta):
        c = c @ d
    return c


@pytest.mark.parametrize("axis", ["inner", "outer"])
def test_increments_reproduce_true_attitude_over_a_full_turn(axis):
    m = _model(imperfections=FixtureImperfections.random(1e-3, 7))
    getattr(m.fixture, axis).move_absolute(0.2, 360.0, 30.0, 60.0)
    t, dtheta, _ = m.generate(m.samples_until(13.0))
    c_start, c_end = m.c_b_i(np.array([0.0, t[-1]]))
    err = log_rotation((_chain(dtheta)).T @ (c_start.T @ c_end))
    assert np.abs(err).max() < 1e-10
    assert np.linalg.norm(dtheta.sum(axis=0)) == pytest.approx(2 * np.pi, rel=2e-3)


def test_stationary_increments_are_earth_rate_and_gravity():
    m = _model(imperfections=FixtureImperfections.random(1e-3, 2))
    m.fixture.outer.move_absolute(0.0, -90.0, 30.0, 60.0)
    m.generate(m.samples_until(5.0))
    t, dtheta, dv = m.generate(2000)
    c_b_ned = m.fixture.c_b_ned(t)[0]
    dt = 1e-3
    w_b = c_b_ned.T @ SITE.earth_rate_ned()
    assert np.linalg.norm(w_b) == pytest.approx(EARTH_RATE, rel=1e-12)
    assert np.abs(dtheta - w_b * dt).max() < 1e-18
    # relative 1e-12: the increments span the exact grid intervals, which differ from 1 ms by
    # the rounding of t ~ 7 s (1e-15 s)
    np.testing.assert_allclose(dv, np.tile(-SITE.g * c_b_ned.T @ [0.0, 0.0, 1.0] * dt, (2000, 1)),
                               rtol=0, atol=1e-12 * SITE.g * dt)
    assert np.allclose(np.diff(t), dt, rtol=0, atol=1e-12)


def test_generate_is_chunk_invariant_without_and_with_noise():
    for noise in (None, GRADES["tactical"].noise):
        unit = random_unit("tactical", 4)
        runs = []
        for chunks in ((6000,), (1, 999, 2500, 2500), (4096, 1, 1903)):
            m = _model(unit=unit, noise=noise, imperfections=FixtureImperfections.random(1e-3, 1))
            m.fixture.inner.move_absolute(0.5, 90.0, 40.0, 80.0)
            m.fixture.outer.move_relative(1.0, -180.0, 60.0, 120.0)
            parts = [m.generate(n) for n in chunks]
            runs.append([np.concatenate([p[i] for p in parts]) for i in range(3)])
            assert m.time == pytest.approx(6.0, abs=1e-12)
        for other in runs[1:]:
            for a, b in zip(runs[0], other, strict=True):
                np.testing.assert_array_equal(a, b)


def test_noise_free_is_deterministic_and_noise_depends_on_seed():
    unit = random_unit("mems", 1)
    a = _model(unit=unit).generate(500)[1]
    b = _model(unit=unit, seed=99).generate(500)[1]
    np.testing.assert_array_equal(a, b)
    noise = GRADES["mems"].noise
    n1 = _model(unit=unit, noise=noise, seed=1).generate(500)[1]
    n2 = _model(unit=unit, noise=noise, seed=2).generate(500)[1]
    assert not np.array_equal(n1, n2)


def test_sensor_errors_are_applied_as_the_srt_model_says():
    rng = np.random.default_rng(11)
    errors = {n: float(rng.normal(0, 1e-3)) for n in PARAM_NAMES}
    bias = np.array([1e-5, -2e-5, 3e-5])
    unit = ImuErrors(errors, bias)
    perfect, faulty = _model(), _model(unit=unit)
    for m in (perfect, faulty):
        m.fixture.inner.move_relative(0.0, 720.0, 90.0, 90.0)
        m.fixture.outer.move_relative(1.0, -500.0, 60.0, 50.0)
    dt_true, dv_true = perfect.generate(12000)[1:]
    dth, dv = faulty.generate(12000)[1:]
    # Recover K (with asymmetry) and b by least squares on the rotating samples.
    mats = ErrorMatrices.from_dict(errors)
    h = np.hstack([dt_true, np.abs(dt_true), np.full((len(dt_true), 1), 1e-3)])
    coef, *_ = np.linalg.lstsq(h, dth, rcond=None)
    k = coef[0:3].T - np.eye(3)
    np.testing.assert_allclose(k, mats.k_lin + mats.k_mis, atol=1e-12)
    np.testing.assert_allclose(np.diag(coef[3:6].T), np.diag(mats.k_asym), atol=1e-12)
    np.testing.assert_allclose(coef[6], bias, rtol=1e-8)
    h = np.hstack([dv_true, np.abs(dv_true), np.full((len(dv_true), 1), 1e-3)])
    coef, *_ = np.linalg.lstsq(h, dv, rcond=None)
    np.testing.assert_allclose(coef[0:3].T - np.eye(3), mats.l_lin + mats.l_mis, atol=1e-10)
    np.testing.assert_allclose(np.diag(coef[3:6].T), np.diag(mats.l_asym), atol=1e-10)
    np.testing.assert_allclose(coef[6], mats.l_bias, rtol=1e-8)
    # gyro misalignment is symmetric: B is the MARS frame
    assert mats.k_mis[0, 1] == mats.k_mis[1, 0] == errors["nxy"] / 2


def test_white_noise_and_bias_instability_have_their_sizes():
    noise = NoiseModel(1e-4, 2e-4, 1e-5, 0.5)
    m = _model(noise=noise, rate=1000.0, seed=5)
    ref = _model(rate=1000.0)
    n = 40000
    _, dth, dv = m.generate(n)
    _, dth0, dv0 = ref.generate(n)
    e_v = (dv - dv0) / np.sqrt(1e-3)
    assert e_v.std(axis=0) == pytest.approx([2e-4] * 3, rel=0.03)
    # gyro: white part std ARW sqrt(dt), the Gauss-Markov part adds b dt (far smaller)
    e_g = dth - dth0
    assert (e_g / np.sqrt(1e-3)).std(axis=0) == pytest.approx([1e-4] * 3, rel=0.03)
    # the Gauss-Markov bias on its own: steady-state std 1e-5 rad/s, correlation time 0.5 s
    stream = NoiseStream(noise, 1000.0, seed=5)
    gm = np.concatenate([stream.take(20000)[2] for _ in range(5)])  # 200 correlation times
    assert gm.std(axis=0) == pytest.approx([1e-5] * 3, rel=0.25)
    lag = 500  # one correlation time
    rho = np.mean(gm[lag:] * gm[:-lag], axis=0) / gm.var(axis=0)
    assert rho == pytest.approx([np.exp(-1)] * 3, abs=0.15)


def test_command_time_never_precedes_generated_samples():
    m = _model()
    m.generate(1500)
    assert m.command_time() == m.time == pytest.approx(1.5)
    # A pacing clock far behind the samples (it starts at -1000 s: at speed 1000 it needs a
    # wall second to reach them, however slow the machine), so model.time wins.
    m.clock = SimClock(speed=1000.0, start=-1000.0)
    assert m.command_time() == m.time
    t_prev = m.generate(10)[0]
    m.fixture.inner.move_absolute(m.command_time(), 90.0, 30.0, 60.0)
    # data already generated stay valid: regenerating them from scratch gives the same
    fresh = _model()
    fresh.fixture.inner.move_absolute(1.51, 90.0, 30.0, 60.0)
    assert fresh.generate(1510)[0][-1] == t_prev[-1]
    np.testing.assert_array_equal(fresh.generate(100)[1], m.generate(100)[1])


def test_random_unit_and_grades():
    for name, g in GRADES.items():
        u = random_unit(name, 1)
        assert set(u.errors) == set(PARAM_NAMES)
        sizes = g.sizes()
        assert all(abs(u.errors[p]) < 6 * sizes[p] for p in PARAM_NAMES)
        assert u.gyro_bias_radps.shape == (3,)
    assert random_unit("tactical", 3).errors == random_unit("tactical", 3).errors
    assert random_unit("tactical", 3).errors != random_unit("tactical", 4).errors
    with pytest.raises(ValueError, match="unknown sensor grade"):
        random_unit("military", 1)
    # section 10 of docs/srt-math.md: navigation ARW 0.002 deg/sqrt(h)
    assert GRADES["navigation"].noise.arw_rad_per_sqrt_s == pytest.approx(
        0.002 * np.pi / 180 / 60
    )


def test_dv_during_motion_matches_a_fine_reference_integral():
    m = _model(imperfections=FixtureImperfections.random(1e-3, 9), rate=100.0)
    # breakpoints at awkward times, not on the sample grid
    m.fixture.outer.move_absolute(0.2003, -90.0, 33.0, 77.0)
    m.fixture.inner.move_absolute(0.4567, 180.0, 50.0, 91.0, 45.0)
    t, _, dv = m.generate(m.samples_until(6.0))
    edges = np.concatenate([[0.0], t])
    sub = 200  # midpoint rule on 200 sub-steps per increment: error ~ (dt/sub)^2 f''
    h = np.diff(edges)[:, None] / sub
    tm = edges[:-1, None] + h * (np.arange(sub)[None, :] + 0.5)
    c = m.fixture.c_b_f(tm.reshape(-1)).reshape(len(t), sub, 3, 3)
    ref = -SITE.g * (c[:, :, 2, :] * h[:, :, None]).sum(axis=1)
    assert np.abs(dv - ref).max() < 1e-9


def test_generate_zero_samples_is_empty():
    m = _model(noise=GRADES["tactical"].noise)
    t, dtheta, dv = m.generate(0)
    assert t.shape == (0,) and dtheta.shape == (0, 3) and dv.shape == (0, 3)
    assert m.time == 0.0


def test_commands_from_another_thread_never_change_generated_samples():
    # The IMU simulator generates in its own thread while the fixture server commands the
    # axes on the event loop: replaying the same commands must give the very same data.
    import threading
    import time

    unit = random_unit("tactical", 2)
    imperfect = FixtureImperfections.random(1e-3, 4)
    live = _model(unit=unit, imperfections=imperfect, rate=2000.0)
    live.clock = SimClock(speed=20.0)
    chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    stop = threading.Event()

    def imu_thread() -> None:
        rng = np.random.default_rng(0)
        while not stop.is_set():
            chunks.append(live.generate(int(rng.integers(1, 400))))

    worker = threading.Thread(target=imu_thread)
    worker.start()
    log = []
    rng = np.random.default_rng(1)
    try:
        for i in range(40):
            t = live.command_time()
            axis = "inner" if i % 2 else "outer"
            target = float(rng.uniform(-400, 400))
            getattr(live.fixture, axis).move_absolute(t, target, 50.0, 200.0)
            log.append((t, axis, target))
            time.sleep(0.005)
    finally:
        stop.set()
        worker.join()
    got = [np.concatenate([c[i] for c in chunks]) for i in range(3)]
    replay = _model(unit=unit, imperfections=imperfect, rate=2000.0)
    for t, axis, target in log:
        getattr(replay.fixture, axis).move_absolute(t, target, 50.0, 200.0)
    want = replay.generate(len(got[0]))
    assert len(got[0]) > 1000
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
