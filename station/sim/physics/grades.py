"""Sensor grade presets: error sizes, noise and the effects the SRT model lacks
(docs/srt-math.md section 10 table; docs/srt-math-extensions.md for g-sensitivity, drift,
quantisation and temperature).

The sizes of the effects beyond the 24 parameters are typical of each class, not of one
product: gyro g-sensitivity ~0 for ring-laser gyros, about 1 deg/h/g for tactical FOG and
MEMS, 10-100 deg/h/g for MEMS; accelerometer bias instability a fraction of the bias;
quantisation of the order of the output resolution of the class (angle and velocity
increments); bias temperature coefficients of an uncompensated sensor.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from station.sim.physics.imu_model import ImuErrors, NoiseModel, Quantization, ThermalModel
from station.srt.params import DEG_H_G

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
    g_sensitivity_deg_h_g: float = 0.0  # one-sigma size of each of the 9 elements of G
    accel_bias_instability_mps2: float = 0.0  # Gauss-Markov accelerometer drift
    accel_bias_corr_time_s: float = 300.0
    quantization: Quantization = field(default_factory=Quantization)
    gyro_bias_per_c_radps: float = 0.0  # bias temperature coefficient, per degC
    accel_bias_per_c_mps2: float = 0.0

    def noise_with_accel_drift(self, white: bool = True) -> NoiseModel:
        """The grade's noise with its accelerometer drift added (white=False: the drifts of
        both sensors without the white noise)."""
        n = self.noise
        return NoiseModel(n.arw_rad_per_sqrt_s if white else 0.0,
                          n.vrw_mps_per_sqrt_s if white else 0.0,
                          n.gyro_bias_instability_radps, n.bias_corr_time_s,
                          self.accel_bias_instability_mps2, self.accel_bias_corr_time_s)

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
        g_sensitivity_deg_h_g=0.005, accel_bias_instability_mps2=2e-6 * _G,
        accel_bias_corr_time_s=300.0, quantization=Quantization(2e-8, 1e-6),
        gyro_bias_per_c_radps=0.001 * _DPH, accel_bias_per_c_mps2=1e-6 * _G,
    ),
    "tactical": Grade(
        "tactical", "tactical grade (HG1700 class)",
        gyro_scale=300e-6, gyro_asym=30e-6, gyro_orth=0.5e-3,
        accel_scale=300e-6, accel_asym=30e-6, accel_mis=0.5e-3,
        accel_bias_mps2=1e-3 * _G, gyro_bias_radps=1.0 * _DPH,
        noise=NoiseModel(0.125 * _DEG * _PER_SQRT_H, 0.065 * _FT * _PER_SQRT_H, 1.0 * _DPH, 300.0),
        g_sensitivity_deg_h_g=1.0, accel_bias_instability_mps2=50e-6 * _G,
        accel_bias_corr_time_s=300.0, quantization=Quantization(1e-6, 1e-5),
        gyro_bias_per_c_radps=0.05 * _DPH, accel_bias_per_c_mps2=10e-6 * _G,
    ),
    "mems": Grade(
        "mems", "tactical MEMS (STIM300 class)",
        gyro_scale=500e-6, gyro_asym=50e-6, gyro_orth=1e-3,
        accel_scale=300e-6, accel_asym=30e-6, accel_mis=1e-3,
        accel_bias_mps2=0.05e-3 * _G, gyro_bias_radps=0.5 * _DPH,
        noise=NoiseModel(0.15 * _DEG * _PER_SQRT_H, 0.06 * _PER_SQRT_H, 0.5 * _DPH, 100.0),
        g_sensitivity_deg_h_g=10.0, accel_bias_instability_mps2=20e-6 * _G,
        accel_bias_corr_time_s=100.0, quantization=Quantization(2e-7, 5e-6),
        gyro_bias_per_c_radps=0.1 * _DPH, accel_bias_per_c_mps2=20e-6 * _G,
    ),
    "consumer": Grade(
        "consumer", "consumer MEMS",
        gyro_scale=2e-2, gyro_asym=2e-3, gyro_orth=5e-3,
        accel_scale=2e-2, accel_asym=2e-3, accel_mis=5e-3,
        accel_bias_mps2=20e-3 * _G, gyro_bias_radps=10.0 * _DPH,
        noise=NoiseModel(0.4 * _DEG * _PER_SQRT_H, 0.2 * _PER_SQRT_H, 5.0 * _DPH, 100.0),
        g_sensitivity_deg_h_g=50.0, accel_bias_instability_mps2=0.5e-3 * _G,
        accel_bias_corr_time_s=100.0, quantization=Quantization(1e-5, 5e-5),
        gyro_bias_per_c_radps=1.0 * _DPH, accel_bias_per_c_mps2=0.2e-3 * _G,
    ),
}


def grade(name: str) -> Grade:
    try:
        return GRADES[name]
    except KeyError:
        choices = ", ".join(GRADES)
        raise ValueError(f"unknown sensor grade {name!r}: choose one of {choices}") from None


def random_unit(grade_name: str, seed: int, g_sensitivity: bool = False,
                temperature_ramp_c: float = 0.0,
                temperature_time_constant_s: float = 600.0) -> ImuErrors:
    """A unit whose 24 errors and gyro biases are drawn N(0, size) with the grade's sizes;
    with g_sensitivity also the 9 elements of G, and with a temperature ramp (degC of
    warm-up) the bias temperature coefficients. The draws of the 24 errors and the bias
    do not depend on the options."""
    g = grade(grade_name)
    rng = np.random.default_rng([int(seed), 0x1A0])
    errors = {n: float(rng.normal(0.0, s)) for n, s in g.sizes().items()}
    bias = rng.normal(0.0, g.gyro_bias_radps, 3)
    gs = rng.normal(0.0, g.g_sensitivity_deg_h_g * DEG_H_G, (3, 3))
    k_gyro = rng.normal(0.0, g.gyro_bias_per_c_radps, 3)
    k_accel = rng.normal(0.0, g.accel_bias_per_c_mps2, 3)
    thermal = None
    if temperature_ramp_c:
        thermal = ThermalModel(25.0, 25.0 + float(temperature_ramp_c),
                               temperature_time_constant_s, k_gyro, k_accel)
    return ImuErrors(errors, bias, gs if g_sensitivity else np.zeros((3, 3)), thermal)
