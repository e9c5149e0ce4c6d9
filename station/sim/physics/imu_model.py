"""The simulated IMU's sensor errors, drift, noise and output quantisation (docs/srt-math.md
section 5, docs/srt-math-extensions.md eqs. [15]-[16]).

dtheta = (I + K_lin + K_mis + K_asym Sign) dtheta_true + (b + b_GM + b_T) dt + G dv_true
         + ARW noise
dv     = (I + L_lin + L_mis + L_asym Sign) dv_true + (l_bias + l_GM + l_T) dt + VRW noise

Sign is taken per axis of the true increment. b_GM and l_GM are first-order Gauss-Markov
biases per axis; b_T and l_T a bias proportional to the change of the unit's temperature
since the start (a warm-up ramp, `ThermalModel`); G the gyro g-sensitivity. The outputs
are then quantised to the least significant bit of the unit with the residual carried to
the next sample (`Quantizer`), as an integrating IMU does, so that no angle or velocity is
lost over time. Noise is drawn in fixed blocks of samples keyed by (seed, block number), so
the noise of sample k is the same however the samples are requested in chunks.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from station.srt.params import DEG_H_G, G_NAMES, PARAM_NAMES, ErrorMatrices, vector_from_dict

NOISE_BLOCK = 4096  # samples per independently seeded noise block


@dataclass(frozen=True, eq=False)
class ThermalModel:
    """A bias ramp with temperature: the unit warms from `start_c` towards `end_c` with time
    constant `time_constant_s` (T(t) = end + (start - end) exp(-t / tau)), and its biases
    change by `gyro_bias_per_c` (3,) rad/s/degC and `accel_bias_per_c` (3,) m/s^2/degC per
    degree of change from the start."""

    start_c: float = 25.0
    end_c: float = 25.0
    time_constant_s: float = 600.0
    gyro_bias_per_c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias_per_c: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        for name in ("gyro_bias_per_c", "accel_bias_per_c"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float).reshape(3))
        if not (np.isfinite(self.time_constant_s) and self.time_constant_s > 0):
            raise ValueError(f"thermal time_constant_s must be positive, got "
                             f"{self.time_constant_s!r}")

    def temperature_c(self, t: np.ndarray) -> np.ndarray:
        """Temperature of the unit at times t (s from the start of the simulation), degC."""
        t = np.asarray(t, dtype=float)
        return self.end_c + (self.start_c - self.end_c) * np.exp(-t / self.time_constant_s)

    def biases(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gyro rad/s, accel m/s^2) bias changes at times t, each (N, 3)."""
        d = self.temperature_c(t) - self.start_c
        return np.outer(d, self.gyro_bias_per_c), np.outer(d, self.accel_bias_per_c)

    def as_dict(self) -> dict[str, object]:
        return {"start_c": float(self.start_c), "end_c": float(self.end_c),
                "time_constant_s": float(self.time_constant_s),
                "gyro_bias_per_c_radps": self.gyro_bias_per_c.tolist(),
                "accel_bias_per_c_mps2": self.accel_bias_per_c.tolist()}


@dataclass(frozen=True, eq=False)
class ImuErrors:
    """The true errors of one unit: the 24 SRT parameters (SI), the gyro bias (rad/s), the
    gyro g-sensitivity G (3, 3) rad/s per m/s^2 (row = gyro axis), and optionally a bias
    ramp with temperature."""

    errors: dict[str, float] = field(default_factory=dict)
    gyro_bias_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    g_sensitivity: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    thermal: ThermalModel | None = None

    def __post_init__(self) -> None:
        full = dict(zip(PARAM_NAMES, vector_from_dict(self.errors).tolist(), strict=True))
        object.__setattr__(self, "errors", full)
        bias = np.asarray(self.gyro_bias_radps, dtype=float).reshape(3)
        object.__setattr__(self, "gyro_bias_radps", bias)
        object.__setattr__(self, "g_sensitivity",
                           np.asarray(self.g_sensitivity, dtype=float).reshape(3, 3))

    @classmethod
    def perfect(cls) -> ImuErrors:
        return cls()

    def matrices(self) -> ErrorMatrices:
        m = ErrorMatrices.from_dict(self.errors)
        return ErrorMatrices(m.k_lin, m.k_asym, m.k_mis, m.l_lin, m.l_asym, m.l_mis, m.l_bias,
                             self.g_sensitivity.copy())

    def as_dict(self) -> dict[str, object]:
        """The truth of the unit: "errors" (the 24, SI), "gyro_bias_radps", and, when the
        unit has them, "g_sensitivity" {gxx ...} (SI) with "g_sensitivity_deg_h_g" and
        "thermal"."""
        b = self.gyro_bias_radps
        out: dict[str, object] = {
            "errors": dict(self.errors),
            "gyro_bias_radps": {"bx": float(b[0]), "by": float(b[1]), "bz": float(b[2])},
        }
        if np.any(self.g_sensitivity):
            flat = self.g_sensitivity.reshape(9)
            out["g_sensitivity"] = {n: float(v) for n, v in zip(G_NAMES, flat, strict=True)}
            out["g_sensitivity_deg_h_g"] = {n: float(v / DEG_H_G)
                                            for n, v in zip(G_NAMES, flat, strict=True)}
        if self.thermal is not None:
            out["thermal"] = self.thermal.as_dict()
        return out


@dataclass(frozen=True)
class NoiseModel:
    """Sensor noise and bias drift, SI units.

    arw_rad_per_sqrt_s : gyro angle random walk; angle noise std per sample = ARW sqrt(dt).
    vrw_mps_per_sqrt_s : accelerometer velocity random walk; likewise for dv.
    gyro_bias_instability_radps : steady-state std of the Gauss-Markov gyro bias.
    bias_corr_time_s : its correlation time.
    accel_bias_instability_mps2 : steady-state std of the Gauss-Markov accelerometer bias.
    accel_bias_corr_time_s : its correlation time (0: the gyro's).
    """

    arw_rad_per_sqrt_s: float
    vrw_mps_per_sqrt_s: float
    gyro_bias_instability_radps: float
    bias_corr_time_s: float
    accel_bias_instability_mps2: float = 0.0
    accel_bias_corr_time_s: float = 0.0

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"noise {name} must be a finite number >= 0, got {v!r}")
        if self.bias_corr_time_s <= 0:
            raise ValueError(
                f"noise bias_corr_time_s must be positive, got {self.bias_corr_time_s}"
            )

    @property
    def accel_corr_time_s(self) -> float:
        return self.accel_bias_corr_time_s or self.bias_corr_time_s

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Quantization:
    """Least significant bit of the outputs: angle increments (rad) and velocity increments
    (m/s); 0 leaves that output unquantised."""

    gyro_rad: float = 0.0
    accel_mps: float = 0.0

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"quantization {name} must be a finite number >= 0, got {v!r}")

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


class Quantizer:
    """Quantises a stream of increments to multiples of `lsb` and carries what each output
    left out into the next one: the running sum of the outputs never differs from the
    running sum of the inputs by more than half a bit."""

    def __init__(self, lsb: float) -> None:
        self.lsb = float(lsb)
        self.residual = np.zeros(3)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.lsb <= 0 or x.shape[0] == 0:
            return x
        # Outputs are the differences of the quantised running sum (residual included).
        s = self.residual + np.cumsum(x, axis=0)
        q = np.round(s / self.lsb)
        out = np.diff(np.vstack([np.zeros((1, 3)), q]), axis=0) * self.lsb
        self.residual = s[-1] - q[-1] * self.lsb
        return out


def apply_errors(
    m: ErrorMatrices, gyro_bias: np.ndarray, dtheta_true: np.ndarray, dv_true: np.ndarray,
    dt: float, accel_bias: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic sensor errors applied to true increments, shapes (N, 3) -> (N, 3).

    gyro_bias : (3,) or (N, 3) rad/s, held constant over each increment.
    accel_bias : (3,) or (N, 3) m/s^2 added to m.l_bias (drift, temperature), or None.
    m.g_sens adds G dv_true to the angle increments [15].
    """
    eye = np.eye(3)
    kd = np.diag(m.k_asym)
    ld = np.diag(m.l_asym)
    dtheta = dtheta_true @ (eye + m.k_lin + m.k_mis).T
    dtheta += kd * np.sign(dtheta_true) * dtheta_true
    dtheta += np.asarray(gyro_bias) * dt
    if np.any(m.g_sens):
        dtheta += dv_true @ m.g_sens.T
    dv = dv_true @ (eye + m.l_lin + m.l_mis).T
    dv += ld * np.sign(dv_true) * dv_true
    dv += m.l_bias * dt
    if accel_bias is not None:
        dv += np.asarray(accel_bias) * dt
    return dtheta, dv


def _gauss_markov(drive: np.ndarray, phi: float, sigma: float, state: np.ndarray
                  ) -> np.ndarray:
    """b[k] = phi b[k-1] + sigma sqrt(1 - phi^2) w[k] for unit normals `drive` (n, 3),
    continuing from `state` (3,): an IIR filter whose state carries across calls."""
    # (Imported here: scipy.signal costs 0.6 s at start-up of every srt-station command.)
    from scipy.signal import lfilter

    gm, _ = lfilter([sigma * np.sqrt(1.0 - phi * phi)], [1.0, -phi], drive, axis=0,
                    zi=(phi * state)[None])
    return gm


class NoiseStream:
    """Per-sample noise of one unit: white gyro/accel noise and the Gauss-Markov biases.

    `take(n)` returns the next n samples; the values of sample k depend only on the seed
    and k, and the Gauss-Markov recursions carry their state across calls. The accelerometer
    drift has its own block stream, so switching it on leaves the other noise unchanged.
    """

    def __init__(self, noise: NoiseModel, sample_rate_hz: float, seed: int) -> None:
        # The Gauss-Markov filter's module (_gauss_markov), imported with the stream and
        # not at its first draw: the import, a second or more on a loaded machine, would
        # hold back a simulated IMU's first samples (the runner gives up after 3 s).
        import scipy.signal  # noqa: F401

        self.noise = noise
        self.dt = 1.0 / float(sample_rate_hz)
        self.seed = int(seed)
        self.index = 0  # next sample index
        self._blocks: dict[int, tuple[int, np.ndarray]] = {}
        self._phi = float(np.exp(-self.dt / noise.bias_corr_time_s))
        self._phi_a = float(np.exp(-self.dt / noise.accel_corr_time_s))
        rng0 = np.random.default_rng([self.seed, 0xB1A5])
        self._gm = rng0.normal(0.0, noise.gyro_bias_instability_radps, 3)  # stationary start
        rng1 = np.random.default_rng([self.seed, 0xACC1])
        self._gm_a = rng1.normal(0.0, noise.accel_bias_instability_mps2, 3)

    def _get_block(self, stream: int, b: int, width: int) -> np.ndarray:
        cached = self._blocks.get(stream)
        if cached is None or cached[0] != b:
            rng = np.random.default_rng([self.seed, stream, b])
            cached = (b, rng.standard_normal((NOISE_BLOCK, width)))
            self._blocks[stream] = cached
        return cached[1]

    def _normals(self, n: int, stream: int, width: int) -> np.ndarray:
        out = np.empty((n, width))
        k, filled = self.index, 0
        while filled < n:
            b, off = divmod(k, NOISE_BLOCK)
            m = min(NOISE_BLOCK - off, n - filled)
            out[filled : filled + m] = self._get_block(stream, b, width)[off : off + m]
            filled += m
            k += m
        return out

    def draw(self, n: int) -> NoiseSample:
        """The next n samples of every noise and drift term."""
        z = self._normals(n, 0x5E1, 9)
        sq = np.sqrt(self.dt)
        gyro = self.noise.arw_rad_per_sqrt_s * sq * z[:, 0:3]
        accel = self.noise.vrw_mps_per_sqrt_s * sq * z[:, 3:6]
        gm = _gauss_markov(z[:, 6:9], self._phi, self.noise.gyro_bias_instability_radps,
                           self._gm)
        self._gm = gm[-1].copy() if n else self._gm
        if self.noise.accel_bias_instability_mps2 > 0:
            za = self._normals(n, 0xACC, 3)
            gm_a = _gauss_markov(za, self._phi_a, self.noise.accel_bias_instability_mps2,
                                 self._gm_a)
            self._gm_a = gm_a[-1].copy() if n else self._gm_a
        else:
            gm_a = np.zeros((n, 3))
        self.index += n
        return NoiseSample(gyro, accel, gm, gm_a)

    def take(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gyro angle noise rad, accel velocity noise m/s, Gauss-Markov gyro bias rad/s),
        each (n, 3): `draw` without the accelerometer drift."""
        d = self.draw(n)
        return d.gyro_rad, d.accel_mps, d.gyro_bias_radps


@dataclass(frozen=True)
class NoiseSample:
    """n samples of noise, each (n, 3): white angle (rad) and velocity (m/s) noise per
    increment, and the Gauss-Markov gyro (rad/s) and accelerometer (m/s^2) biases."""

    gyro_rad: np.ndarray
    accel_mps: np.ndarray
    gyro_bias_radps: np.ndarray
    accel_bias_mps2: np.ndarray
