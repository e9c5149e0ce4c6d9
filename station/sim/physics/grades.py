"""Sensor grade presets: error sizes and noise (SRT-MATH.md section 10 table)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from station.sim.physics.imu_model import ImuErrors, NoiseModel

_DEG = np.pi / 180.0
_PER_SQRT_H = 1.0 / 60.0  # 1/sqrt(h) in 1/sqrt(s)
_DPH = _DEG / 3600.0  # deg/h in rad/s
_G = 9.80665
_FT = 0.3048


@dataclass(frozen=True)
class Grade:
    """Typical one-sigma sizes of a sensor grade's errors (SI) and its noise."""

    name: str
    title: str
    gyro_scale: float  # kxx.. (dimensionless)
    gyro_asym: float  # kxxx..
    gyro_orth: float  # nxy.. rad
    accel_scale: float  # lxx..
    accel_asym: float  # lxxx..
    accel_mis: float  # mxy.. rad
    accel_bias_mps2: float  # lx..
    gyro_bias_radps: float  # bx..
    noise: NoiseModel

    def sizes(self) -> dict[str, float]:
        """One-sigma size of each of the 24 parameters, by name."""
        groups = (
            ("kxx kyy kzz", self.gyro_scale), ("kxxx kyyy kzzz", self.gyro_asym),
            ("nxy nyz nzx", self.gyro_orth), ("lxx lyy lzz", self.accel_scale),
            ("lxxx lyyy lzzz", self.accel_asym), ("mxy mxz myx myz mzx mzy", self.accel_mis),
            ("lx ly lz", self.accel_bias_mps2),
        )  # fmt: skip
        return {n: size for names, size in groups for n in names.split()}


GRADES: dict[str, Grade] = {
    "navigation": Grade(
        "navigation", "navigation grade (HG9900 class)",
        gyro_scale=5e-6, gyro_asym=1e-6, gyro_orth=20e-6,
        accel_scale=100e-6, accel_asym=10e-6, accel_mis=20e-6,
        accel_bias_mps2=25e-6 * _G, gyro_bias_radps=0.005 * _DPH,
        noise=NoiseModel(0.002 * _DEG * _PER_SQRT_H, 0.0025 * _PER_SQRT_H, 0.0035 * _DPH, 300.0),
    ),
    "tactical": Grade(
        "tactical", "tactical grade (HG1700 class)",
        gyro_scale=300e-6, gyro_asym=30e-6, gyro_orth=0.5e-3,
        accel_scale=300e-6, accel_asym=30e-6, accel_mis=0.5e-3,
        accel_bias_mps2=1e-3 * _G, gyro_bias_radps=1.0 * _DPH,
        noise=NoiseModel(0.125 * _DEG * _PER_SQRT_H, 0.065 * _FT * _PER_SQRT_H, 1.0 * _DPH, 300.0),
    ),
    "mems": Grade(
        "mems", "tactical MEMS (STIM300 class)",
        gyro_scale=500e-6, gyro_asym=50e-6, gyro_orth=1e-3,
        accel_scale=300e-6, accel_asym=30e-6, accel_mis=1e-3,
        accel_bias_mps2=0.05e-3 * _G, gyro_bias_radps=0.5 * _DPH,
        noise=NoiseModel(0.15 * _DEG * _PER_SQRT_H, 0.06 * _PER_SQRT_H, 0.5 * _DPH, 100.0),
    ),
    "consumer": Grade(
        "consumer", "consumer MEMS",
        gyro_scale=2e-2, gyro_asym=2e-3, gyro_orth=5e-3,
        accel_scale=2e-2, accel_asym=2e-3, accel_mis=5e-3,
        accel_bias_mps2=20e-3 * _G, gyro_bias_radps=10.0 * _DPH,
        noise=NoiseModel(0.4 * _DEG * _PER_SQRT_H, 0.2 * _PER_SQRT_H, 5.0 * _DPH, 100.0),
    ),
}


def grade(name: str) -> Grade:
    try:
        return GRADES[name]
    except KeyError:
        choices = ", ".join(GRADES)
        raise ValueError(f"unknown sensor grade {name!r}: choose one of {choices}") from None


def random_unit(grade_name: str, seed: int) -> ImuErrors:
    """A unit whose 24 errors and gyro biases are drawn N(0, size) with the grade's sizes."""
    g = grade(grade_name)
    rng = np.random.default_rng([int(seed), 0x1A0])
    errors = {n: float(rng.normal(0.0, s)) for n, s in g.sizes().items()}
    bias = rng.normal(0.0, g.gyro_bias_radps, 3)
    return ImuErrors(errors, bias)
