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
from station.sim.physics.imu_model import ImuErrors, NoiseModel
from station.sim.physics.model import PhysicsModel
from station.srt.earth import Site
from station.srt.sequences import SEQUENCES, TABLE1_ORDER, Sequence, fixture_moves

_CHUNK = 50_000  # samples per generate() call: bounds memory of the (N, 3, 3) temporaries


@dataclass(frozen=True)
class ScenarioConfig:
    """Everything that defines a simulated run. Explicit values override the grade's draws.

    errors : the 24 SRT parameters by name (missing ones 0); None draws them from the grade.
    gyro_bias_radps : (3,) rad/s; None draws it from the grade (with `errors` given: zero).
    noise : True for the grade's noise, False for none, or an explicit NoiseModel.
    imperfections : explicit fixture errors; None draws them with `fixture_error_rad`.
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
        if self.errors is None:
            drawn = random_unit(self.grade, self.seed)
            if self.gyro_bias_radps is None:
                return drawn
            return ImuErrors(drawn.errors, np.asarray(self.gyro_bias_radps))
        bias = np.zeros(3) if self.gyro_bias_radps is None else np.asarray(self.gyro_bias_radps)
        return ImuErrors(dict(self.errors), bias)

    def noise_model(self) -> NoiseModel | None:
        if isinstance(self.noise, NoiseModel):
            return self.noise
        return grade(self.grade).noise if self.noise else None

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
    model = PhysicsModel(
        config.site, unit, noise, fixture, config.sample_rate_hz, config.seed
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
            # The truth names the gravity the simulation used, surveyed or normal.
            "site": replace(config.site, gravity_mps2=config.site.g).as_dict(),
            "sample_rate_hz": float(config.sample_rate_hz),
        }
    )
    return rec, truth
