"""The simulated IMU's sensor errors and noise (SRT-MATH.md section 5).

dtheta = (I + K_lin + K_mis + K_asym Sign) dtheta_true + (b + b_GM) dt + ARW noise
dv     = (I + L_lin + L_mis + L_asym Sign) dv_true + l_bias dt + VRW noise

Sign is taken per axis of the true increment. b_GM is a first-order Gauss-Markov gyro bias
per axis. Noise is drawn in fixed blocks of samples keyed by (seed, block number), so the
noise of sample k is the same however the samples are requested in chunks.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from station.srt.params import PARAM_NAMES, ErrorMatrices, vector_from_dict

NOISE_BLOCK = 4096  # samples per independently seeded noise block


@dataclass(frozen=True, eq=False)
class ImuErrors:
    """The true errors of one unit: the 24 SRT parameters (SI) and the gyro bias (rad/s)."""

    errors: dict[str, float] = field(default_factory=dict)
    gyro_bias_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        full = dict(zip(PARAM_NAMES, vector_from_dict(self.errors).tolist(), strict=True))
        object.__setattr__(self, "errors", full)
        bias = np.asarray(self.gyro_bias_radps, dtype=float).reshape(3)
        object.__setattr__(self, "gyro_bias_radps", bias)

    @classmethod
    def perfect(cls) -> ImuErrors:
        return cls()

    def matrices(self) -> ErrorMatrices:
        return ErrorMatrices.from_dict(self.errors)

    def as_dict(self) -> dict[str, object]:
        b = self.gyro_bias_radps
        return {
            "errors": dict(self.errors),
            "gyro_bias_radps": {"bx": float(b[0]), "by": float(b[1]), "bz": float(b[2])},
        }


@dataclass(frozen=True)
class NoiseModel:
    """Sensor noise, SI units.

    arw_rad_per_sqrt_s : gyro angle random walk; angle noise std per sample = ARW sqrt(dt).
    vrw_mps_per_sqrt_s : accelerometer velocity random walk; likewise for dv.
    gyro_bias_instability_radps : steady-state std of the Gauss-Markov gyro bias.
    bias_corr_time_s : its correlation time.
    """

    arw_rad_per_sqrt_s: float
    vrw_mps_per_sqrt_s: float
    gyro_bias_instability_radps: float
    bias_corr_time_s: float

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"noise {name} must be a finite number >= 0, got {v!r}")
        if self.bias_corr_time_s <= 0:
            raise ValueError(
                f"noise bias_corr_time_s must be positive, got {self.bias_corr_time_s}"
            )

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def apply_errors(
    m: ErrorMatrices, gyro_bias: np.ndarray, dtheta_true: np.ndarray, dv_true: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic sensor errors applied to true increments, shapes (N, 3) -> (N, 3).

    gyro_bias : (3,) or (N, 3) rad/s, held constant over each increment.
    """
    eye = np.eye(3)
    kd = np.diag(m.k_asym)
    ld = np.diag(m.l_asym)
    dtheta = dtheta_true @ (eye + m.k_lin + m.k_mis).T
    dtheta += kd * np.sign(dtheta_true) * dtheta_true
    dtheta += np.asarray(gyro_bias) * dt
    dv = dv_true @ (eye + m.l_lin + m.l_mis).T
    dv += ld * np.sign(dv_true) * dv_true
    dv += m.l_bias * dt
    return dtheta, dv


class NoiseStream:
    """Per-sample noise of one unit: white gyro/accel noise and the Gauss-Markov gyro bias.

    `take(n)` returns the next n samples; the values of sample k depend only on the seed
    and k, and the Gauss-Markov recursion carries its state across calls.
    """

    def __init__(self, noise: NoiseModel, sample_rate_hz: float, seed: int) -> None:
        self.noise = noise
        self.dt = 1.0 / float(sample_rate_hz)
        self.seed = int(seed)
        self.index = 0  # next sample index
        self._block_no = -1
        self._block = np.empty((0, 9))
        self._phi = float(np.exp(-self.dt / noise.bias_corr_time_s))
        sigma_b = noise.gyro_bias_instability_radps
        rng0 = np.random.default_rng([self.seed, 0xB1A5])
        self._gm = rng0.normal(0.0, sigma_b, 3)  # start in the stationary distribution
        self._gm_drive = sigma_b * np.sqrt(1.0 - self._phi * self._phi)

    def _get_block(self, b: int) -> np.ndarray:
        if b != self._block_no:
            rng = np.random.default_rng([self.seed, 0x5E1, b])
            self._block = rng.standard_normal((NOISE_BLOCK, 9))
            self._block_no = b
        return self._block

    def _normals(self, n: int) -> np.ndarray:
        out = np.empty((n, 9))
        k, filled = self.index, 0
        while filled < n:
            b, off = divmod(k, NOISE_BLOCK)
            m = min(NOISE_BLOCK - off, n - filled)
            out[filled : filled + m] = self._get_block(b)[off : off + m]
            filled += m
            k += m
        return out

    def take(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gyro angle noise rad, accel velocity noise m/s, Gauss-Markov bias rad/s), (n, 3)."""
        z = self._normals(n)
        self.index += n
        sq = np.sqrt(self.dt)
        gyro = self.noise.arw_rad_per_sqrt_s * sq * z[:, 0:3]
        accel = self.noise.vrw_mps_per_sqrt_s * sq * z[:, 3:6]
        # b[k] = phi b[k-1] + drive w[k]: an IIR filter whose state carries across calls.
        # (Imported here: scipy.signal costs 0.6 s at start-up of every srt-station command.)
        from scipy.signal import lfilter

        gm, _ = lfilter(
            [self._gm_drive], [1.0, -self._phi], z[:, 6:9], axis=0, zi=(self._phi * self._gm)[None]
        )
        self._gm = gm[-1].copy() if n else self._gm
        return gyro, accel, gm
