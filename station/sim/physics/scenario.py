"""Offline SRT run: one simulated unit through a list of sequences -> Recording + truth.

One PhysicsModel for the whole run, so time, gyro bias and noise run on across sequences.
Per sequence: move the fixture to the start angles (not recorded), settle, record the start
window, execute the rotations (station.srt.sequences.fixture_moves) with acceleration-
limited moves at the given rate, settle, record the end window. A sequence's data start
exactly at its start window's beginning, where the attitude integration starts (C = I).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from station.recording import MIN_WINDOW_S, MIN_WINDOW_SAMPLES, Recording, SequenceRecord
from station.sim.physics.fixture_model import FixtureImperfections, FixtureTruth
from station.sim.physics.grades import grade, random_unit
from station.sim.physics.imu_model import ImuErrors, NoiseModel, Quantization
from station.sim.physics.model import PhysicsModel
from station.srt.earth import Site
from station.srt.params import G_NAMES, vector_from_dict
from station.srt.sequences import SEQUENCES, TABLE1_ORDER, Sequence, fixture_moves

_CHUNK = 50_000  # samples per generate() call: bounds memory of the (N, 3, 3) temporaries


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything that defines a simulated run. Explicit values override the grade's draws.

    errors : the 24 SRT parameters by name (missing ones 0); None draws them from the grade.
    gyro_bias_radps : (3,) rad/s; None draws it from the grade (with `errors` given: zero).
    noise : True for the grade's noise, False for none, or an explicit NoiseModel.
    imperfections : explicit fixture errors; None draws them with `fixture_error_rad`.
    g_sensitivity : gyro g-sensitivity G: False/None for none, True for the grade's size,
        a number for that size in deg/h/g (each element drawn N(0, size)), or explicit SI
        values by name (gxx ... gzz, rad/s per m/s^2).
    accel_drift : add the grade's Gauss-Markov accelerometer bias drift to the noise (with
        noise=False: the drift alone).
    quantization : quantise the outputs with the residual carried: True for the grade's
        resolution, or an explicit Quantization.
    temperature_ramp_c : warm-up of the unit during the run, degC (time constant
        `temperature_time_constant_s`), acting through the grade's bias temperature
        coefficients; 0 for none.
    """

    grade: str = "navigation"
    seed: int = 0
    sequences: tuple[str | Sequence, ...] = TABLE1_ORDER
    rate_dps: float = 30.0
    accel_dps2: float = 60.0
    sample_rate_hz: float = 1000.0
    window_s: float = 10.0
    settle_s: float = 2.0
    noise: bool | NoiseModel = True
    fixture_error_rad: float = 1e-3
    site: Site = field(default_factory=lambda: Site(45.0, 100.0, 30.0))
    serial: str = "SIM-0001"
    errors: Mapping[str, float] | None = None
    gyro_bias_radps: tuple[float, float, float] | None = None
    imperfections: FixtureImperfections | None = None
    g_sensitivity: bool | float | Mapping[str, float] | None = None
    accel_drift: bool = False
    quantization: bool | Quantization = False
    temperature_ramp_c: float = 0.0
    temperature_time_constant_s: float = 600.0

    @classmethod
    def realistic(cls, grade_name: str = "tactical", seed: int = 0, **kw: Any) -> ScenarioConfig:
        """Every effect of the grade at once: white noise, gyro and accelerometer drift,
        g-sensitivity and quantisation (options in `kw` override)."""
        opts: dict[str, Any] = {"noise": True, "g_sensitivity": True, "accel_drift": True,
                                "quantization": True, **kw}
        return cls(grade=grade_name, seed=seed, **opts)

    def __post_init__(self) -> None:
        grade(self.grade)  # validates the name
        if int(self.seed) < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed}")
        for name in ("rate_dps", "accel_dps2", "sample_rate_hz", "window_s"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        if not (np.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s!r}")
        if not (np.isfinite(self.fixture_error_rad) and self.fixture_error_rad >= 0):
            raise ValueError(f"fixture_error_rad must be >= 0, got {self.fixture_error_rad!r}")
        if not self.sequences:
            raise ValueError("at least one sequence is needed")
        if not np.isfinite(self.temperature_ramp_c):
            raise ValueError(f"temperature_ramp_c must be finite, got {self.temperature_ramp_c!r}")
        gs = self.g_sensitivity
        if isinstance(gs, Mapping):
            unknown = sorted(set(gs) - set(G_NAMES))
            if unknown:
                raise ValueError(f"unknown g-sensitivity name(s) {', '.join(unknown)}: use "
                                 + " ".join(G_NAMES))
        elif gs is not None and not isinstance(gs, bool) and not (
                np.isfinite(float(gs)) and float(gs) >= 0):
            raise ValueError(f"g_sensitivity size must be >= 0 deg/h/g, got {gs!r}")
        if self.window_s < MIN_WINDOW_S or self.window_s * self.sample_rate_hz < MIN_WINDOW_SAMPLES:
            raise ValueError(
                f"window_s {self.window_s} is too short: a recording needs windows of at least "
                f"{MIN_WINDOW_S} s and {MIN_WINDOW_SAMPLES} samples"
            )

    def resolved_sequences(self) -> tuple[Sequence, ...]:
        out = []
        for s in self.sequences:
            if isinstance(s, Sequence):
                out.append(s)
            elif s in SEQUENCES:
                out.append(SEQUENCES[s])
            else:
                raise ValueError(
                    f"unknown sequence {s!r}: Table 1 ids are {', '.join(TABLE1_ORDER)}"
                )
        return tuple(out)

    def unit(self) -> ImuErrors:
        g = grade(self.grade)
        gs = self.g_sensitivity
        size = 0.0 if gs is None or gs is False or isinstance(gs, Mapping) else (
            g.g_sensitivity_deg_h_g if gs is True else float(gs))
        # The grade's draws of G are unit-free normals times its size: rescale to `size`.
        drawn = random_unit(self.grade, self.seed, g_sensitivity=True,
                            temperature_ramp_c=self.temperature_ramp_c,
                            temperature_time_constant_s=self.temperature_time_constant_s)
        scale = size / g.g_sensitivity_deg_h_g if g.g_sensitivity_deg_h_g else 0.0
        g_matrix = drawn.g_sensitivity * scale
        if isinstance(gs, Mapping):
            g_matrix = vector_from_dict(gs, G_NAMES).reshape(3, 3)
        if self.errors is None:
            bias = (drawn.gyro_bias_radps if self.gyro_bias_radps is None
                    else np.asarray(self.gyro_bias_radps))
            return ImuErrors(drawn.errors, bias, g_matrix, drawn.thermal)
        bias = np.zeros(3) if self.gyro_bias_radps is None else np.asarray(self.gyro_bias_radps)
        return ImuErrors(dict(self.errors), bias, g_matrix, drawn.thermal)

    def noise_model(self) -> NoiseModel | None:
        g = grade(self.grade)
        base = self.noise if isinstance(self.noise, NoiseModel) else (
            g.noise if self.noise else None)
        if not self.accel_drift:
            return base
        if base is None:
            base = NoiseModel(0.0, 0.0, 0.0, g.noise.bias_corr_time_s)
        return replace(base, accel_bias_instability_mps2=g.accel_bias_instability_mps2,
                       accel_bias_corr_time_s=g.accel_bias_corr_time_s)

    def quantization_model(self) -> Quantization | None:
        if isinstance(self.quantization, Quantization):
            return self.quantization
        return grade(self.grade).quantization if self.quantization else None

    def fixture_imperfections(self) -> FixtureImperfections:
        if self.imperfections is not None:
            return self.imperfections
        return FixtureImperfections.random(self.fixture_error_rad, self.seed)


def _nearest_equivalent(current_deg: float, start_deg: float) -> float:
    """The angle equal to start_deg modulo 360 that is closest to current_deg."""
    return start_deg + 360.0 * round((current_deg - start_deg) / 360.0)


def _run_until(model: PhysicsModel, t_end: float, keep: list | None) -> None:
    n = model.samples_until(t_end)
    while n > 0:
        m = min(n, _CHUNK)
        out = model.generate(m)
        if keep is not None:
            keep.append(out)
        n -= m


def _wait_still(model: PhysicsModel) -> float:
    """Time at which both axes have stopped."""
    return max(model.time, model.fixture.inner.motion_end, model.fixture.outer.motion_end)


def simulate_run(
    config: ScenarioConfig, progress: Callable[[int, str], None] | None = None
) -> tuple[Recording, dict[str, Any]]:
    """Simulate the run of `config`: the recording and its truth dictionary (no files).

    progress(i, key) is called after sequence i (1-based) is done.
    """
    seqs = config.resolved_sequences()
    unit = config.unit()
    noise = config.noise_model()
    imperfections = config.fixture_imperfections()
    fixture = FixtureTruth.for_site(config.site, imperfections)
    quantization = config.quantization_model()
    model = PhysicsModel(
        config.site, unit, noise, fixture, config.sample_rate_hz, config.seed,
        quantization=quantization,
    )
    v, a = config.rate_dps, config.accel_dps2
    records = []
    for i, seq in enumerate(seqs):
        key = f"s{i}"
        # Move to the start angles (not recorded), then settle.
        t_cmd = model.time
        inner_target = _nearest_equivalent(fixture.inner.state(t_cmd).pos_deg, seq.inner_deg)
        outer_target = _nearest_equivalent(fixture.outer.state(t_cmd).pos_deg, seq.outer_deg)
        fixture.inner.move_absolute(t_cmd, inner_target, v, a)
        fixture.outer.move_absolute(t_cmd, outer_target, v, a)
        _run_until(model, _wait_still(model) + config.settle_s, None)

        chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        t_start = model.time
        _run_until(model, t_start + config.window_s, chunks)
        start_window = (t_start, model.time)
        for move in fixture_moves(seq):
            axis = fixture.inner if move.axis == "inner" else fixture.outer
            t_done = axis.move_relative(model.time, move.delta_deg, v, a)
            _run_until(model, t_done, chunks)
        _run_until(model, model.time + config.settle_s, chunks)
        t_end_start = model.time
        _run_until(model, t_end_start + config.window_s, chunks)
        end_window = (t_end_start, model.time)

        t = np.concatenate([c[0] for c in chunks])
        dtheta = np.concatenate([c[1] for c in chunks])
        dv = np.concatenate([c[2] for c in chunks])
        records.append(
            SequenceRecord(key, seq, float(v), start_window, end_window, t, dtheta, dv, {})
        )
        if progress is not None:
            progress(i + 1, key)

    rec = Recording(
        site=config.site,
        sample_rate_hz=float(config.sample_rate_hz),
        serial=config.serial,
        sequences=tuple(records),
        meta_extra={"simulated": {"grade": config.grade, "seed": int(config.seed)}},
    )
    truth: dict[str, Any] = unit.as_dict()
    truth.update(
        {
            "grade": config.grade,
            "seed": int(config.seed),
            "fixture_imperfections": imperfections.as_dict(),
            "noise": noise.as_dict() if noise is not None else None,
            "quantization": quantization.as_dict() if quantization is not None else None,
            # The truth names the gravity the simulation used, surveyed or normal.
            "site": replace(config.site, gravity_mps2=config.site.g).as_dict(),
            "sample_rate_hz": float(config.sample_rate_hz),
        }
    )
    return rec, truth
