"""What a set of sequences can determine, decided structurally (docs/srt-math-extensions.md
eq. [21] and section "Observability").

One function, `structural`, used by processing, test design and (through processing) the
runner: the nominal design matrix of the sequences (eqs. [3]-[5] for the 24 parameters, eq.
[17] for the g-sensitivities, with the gyro rows that see G in the stationary windows) is
scaled column by column to unit norm, and its singular values below `tol` times the largest
span combinations the data cannot see. A minimal set of parameters, chosen in a stated
order (asymmetries first, then the g-sensitivities, then the rest from the end of the
list), is held at the input coefficient set; every estimated parameter that then absorbs
held ones is reported as the combination it really is, e.g. kxx + kxxx without sequences
1a-3a. Pure: arrays in, a frozen dataclass out.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from collections.abc import Sequence as SeqType
from dataclasses import dataclass
from typing import Any

import numpy as np

from station.srt.gyro_bias import SequenceTiming, g_sensitivity_tensor
from station.srt.model import horizontal_axes, sequence_sensitivity
from station.srt.params import (
    ALL_NAMES,
    G_NAMES,
    GROUP_OF,
    N_PARAMS,
    PARAM_NAMES,
    names_for,
)
from station.srt.rotation import skew
from station.srt.sequences import Sequence

#: Relative singular value (of the column-scaled nominal design matrix) below which a
#: direction counts as unseen. The nominal matrix is exact to rounding (about 1e-15 on its
#: structural zeros), while the weakest direction a sensible test sees is above 1e-4.
OBSERVABILITY_TOL = 1e-8

#: Order in which parameters are held when the sequences cannot separate them.
HOLD_PREFERENCE: tuple[str, ...] = ("kxxx", "kyyy", "kzzz", "lxxx", "lyyy", "lzzz",
                                    *G_NAMES, *reversed(PARAM_NAMES))

#: Default prior one-sigma of a held parameter, display units per group: a unit that
#: passes the default profile's max_abs limits is taken as uniform within +/- max_abs, so
#: sigma = max_abs / sqrt(3); the g-sensitivities as uniform within +/- 100 deg/h/g, the
#: upper end of MEMS gyros.
DEFAULT_HELD_PRIOR_DISPLAY: dict[str, float] = {
    "gyro_scale": 5000.0 / np.sqrt(3.0), "gyro_asym": 2000.0 / np.sqrt(3.0),
    "gyro_orth": 5000.0 / np.sqrt(3.0), "accel_scale": 5000.0 / np.sqrt(3.0),
    "accel_asym": 2000.0 / np.sqrt(3.0), "accel_mis": 5000.0 / np.sqrt(3.0),
    "accel_bias": 10000.0 / np.sqrt(3.0), "gyro_gsens": 100.0 / np.sqrt(3.0),
}


def held_prior_sigma(overrides: Mapping[str, float] | None = None,
                     names: tuple[str, ...] = ALL_NAMES) -> np.ndarray:
    """Prior one-sigma of each parameter (SI), shape (len(names),): `overrides` by
    parameter name (SI), else DEFAULT_HELD_PRIOR_DISPLAY of its group."""
    out = []
    for n in names:
        if overrides and n in overrides:
            out.append(float(overrides[n]))
        else:
            g = GROUP_OF[n]
            out.append(DEFAULT_HELD_PRIOR_DISPLAY[g.key] * g.display_scale)
    return np.array(out)


@dataclass(frozen=True)
class Confounded:
    """An estimated parameter that absorbs held ones: its estimate is really the
    combination sum_j terms[j] * j (display units: ppm, urad, ug, deg/h/g), the held
    parameters being at their input values."""

    parameter: str
    terms: dict[str, float]
    held: tuple[str, ...]

    @property
    def combination(self) -> str:
        """In words, e.g. "kxx + kxxx" or "lx - 0.99 lxx + 1.01 lxxx"."""
        parts = []
        for name, c in self.terms.items():
            mag = abs(c)
            coef = "" if abs(mag - 1.0) < 5e-3 else f"{mag:.3g} "
            sign = "-" if c < 0 else "+"
            parts.append((sign, f"{coef}{name}"))
        text = parts[0][1] if parts[0][0] == "+" else "-" + parts[0][1]
        return text + "".join(f" {s} {t}" for s, t in parts[1:])

    def as_dict(self) -> dict[str, Any]:
        return {"parameter": self.parameter, "combination": self.combination,
                "terms": dict(self.terms), "held": list(self.held)}


@dataclass(frozen=True)
class Observability:
    """What a set of sequences determines.

    names : the parameters considered (24, or 33 with the g-sensitivities).
    rank : rank of the scaled nominal design matrix.  free / held : names estimated and
    held at the input coefficient set.  confounded : the estimated parameters that absorb
    held ones, as combinations.  leverage : (len(free), len(held)) SI, A_f^+ A_h on the
    nominal matrix.  singular_values : of the scaled matrix, largest first.  tol : the
    relative tolerance used.  condition : largest over smallest retained singular value.
    null_space : (n - rank, n) orthonormal unseen directions of the scaled parameters.
    """

    names: tuple[str, ...]
    rank: int
    n_measurements: int
    free: tuple[str, ...]
    held: tuple[str, ...]
    confounded: tuple[Confounded, ...]
    leverage: np.ndarray
    singular_values: np.ndarray
    tol: float
    condition: float
    null_space: np.ndarray

    @property
    def complete(self) -> bool:
        return not self.held

    @property
    def unobservable(self) -> tuple[str, ...]:
        """Every parameter that takes part in an unseen combination (held or confounded)."""
        weight = (np.sqrt(np.sum(self.null_space**2, axis=0)) if self.null_space.size
                  else np.zeros(len(self.names)))
        return tuple(n for n, w in zip(self.names, weight, strict=True) if w > 1e-6)

    @property
    def free_index(self) -> list[int]:
        return [self.names.index(n) for n in self.free]

    def describe(self) -> str:
        if self.complete:
            return (f"all {len(self.names)} parameters observable from {self.n_measurements} "
                    f"measurements (condition {self.condition:.3g})")
        seen = "; ".join(f"only {c.combination} is seen" for c in self.confounded)
        return (f"rank {self.rank} of {len(self.names)}: cannot separate "
                + ", ".join(self.unobservable) + "; held at the input coefficients: "
                + ", ".join(self.held) + (f"; {seen}" if seen else ""))

    def as_dict(self) -> dict[str, Any]:
        return {"rank": self.rank, "parameters": len(self.names), "held": list(self.held),
                "confounded": [c.as_dict() for c in self.confounded],
                "tolerance": self.tol,
                "condition": self.condition if np.isfinite(self.condition) else None}


def nominal_timing(seq: Sequence, rate_dps: float = 30.0, window_s: float = 10.0,
                   dwell_s: float = 2.0) -> SequenceTiming:
    """A constant-rate time line of `seq` for the g-sensitivity columns of the design."""
    rate = np.deg2rad(rate_dps if rate_dps > 0 else 30.0)
    return SequenceTiming.uniform(seq, float(rate), float(window_s), float(dwell_s))


def nominal_design(
    sequences: SeqType[Sequence],
    g: float,
    g_sensitivity: bool = False,
    timings: SeqType[SequenceTiming] | None = None,
) -> np.ndarray:
    """The nominal design matrix, shape (m, n): per sequence its 4 measurements
    (eqs. [3]-[5], and eq. [17] for G) and, with the g-sensitivities, its 3 gyro rows
    (end minus start window mean rate, which see G (f_End - f_Strt)), those scaled by
    g T_Meas to m/s^2 (the tilt rate error over a window)."""
    names = names_for(g_sensitivity)
    rows = []
    for i, seq in enumerate(sequences):
        a = np.zeros((4, len(names)))
        a[:, :N_PARAMS] = sequence_sensitivity(seq, g)
        if g_sensitivity:
            timing = timings[i] if timings is not None else nominal_timing(seq)
            u = seq.u_down_start()
            tg = g_sensitivity_tensor(seq, timing, g, u)  # (3, 3, 3)
            hx = horizontal_axes(u)
            a[:2, N_PARAMS:] = (g * (hx @ skew(u)) @ tg.reshape(3, 9))
            df = -g * (seq.c_end_start().T @ u - u)  # f_End - f_Strt in B
            z = np.kron(np.eye(3), df[None, :]) * g * timing.t_meas_s  # (3, 9)
            rows.append(a)
            rows.append(np.hstack([np.zeros((3, N_PARAMS)), z]))
        else:
            rows.append(a)
    return np.vstack(rows)


def structural(
    sequences: SeqType[Sequence],
    g: float = 9.80665,
    g_sensitivity: bool = False,
    timings: SeqType[SequenceTiming] | None = None,
    tol: float = OBSERVABILITY_TOL,
) -> Observability:
    """The structural observability of `sequences` (see the module docstring)."""
    return _structural(tuple(sequences), float(g), bool(g_sensitivity),
                       None if timings is None else tuple(timings), float(tol))


@functools.lru_cache(maxsize=64)
def _structural(sequences: tuple[Sequence, ...], g: float, g_sensitivity: bool,
                timings: tuple[SequenceTiming, ...] | None, tol: float) -> Observability:
    # Cached: a station processes the same profile's sequences run after run.
    names = names_for(g_sensitivity)
    a = nominal_design(sequences, g, g_sensitivity, timings)
    return decide(a, names, tol, 4 * len(sequences))


def decide(a: np.ndarray, names: tuple[str, ...], tol: float = OBSERVABILITY_TOL,
           n_measurements: int | None = None) -> Observability:
    """Observability from a design matrix a (m, n) with columns named `names`.

    Each column is first expressed per display unit (the effect of 1 ppm, urad, ug or
    deg/h/g); entries below `tol` times the largest effect are rounding and count as zero
    (a column of them is a parameter the sequences do not see at all); the columns are then
    scaled to unit norm for the singular values."""
    disp = np.array([GROUP_OF[n].display_scale for n in names])
    ad = a * disp
    ad = np.where(np.abs(ad) > tol * np.max(np.abs(ad)), ad, 0.0)
    a = ad / disp
    norms = np.linalg.norm(ad, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    an = ad / scale
    s_all = np.linalg.svd(an, compute_uv=False)
    smax = float(s_all[0]) if s_all.size and s_all[0] > 0 else 1.0

    def rank(cols: list[int]) -> int:
        if not cols:
            return 0
        s = np.linalg.svd(an[:, cols], compute_uv=False)
        return int(np.sum(s > tol * smax))

    free = list(range(len(names)))
    r = rank(free)
    for name in HOLD_PREFERENCE:
        if r == len(free):
            break
        if name not in names:
            continue
        j = names.index(name)
        trial = [c for c in free if c != j]
        if rank(trial) == r:
            free = trial
    held = [j for j in range(len(names)) if j not in free]
    _, s, vt = np.linalg.svd(an, full_matrices=True)
    null = vt[r:]
    lev = np.zeros((len(free), len(held)))
    confounded = []
    if held:
        # A_f^+ A_h on the unscaled nominal matrix: what each free estimate absorbs.
        lev = np.linalg.lstsq(a[:, free], a[:, held], rcond=None)[0]
        disp = np.array([GROUP_OF[n].display_scale for n in names])
        for fi, jf in enumerate(free):
            c = lev[fi] * disp[held] / disp[jf]  # in display units
            big = np.abs(c) > 1e-6
            if not np.any(big):
                continue
            terms = {names[jf]: 1.0}
            terms.update({names[held[k]]: float(c[k]) for k in np.nonzero(big)[0]})
            confounded.append(Confounded(names[jf], terms,
                                         tuple(names[held[k]] for k in np.nonzero(big)[0])))
    s_free = np.linalg.svd(an[:, free], compute_uv=False) if free else np.zeros(0)
    cond = float(s_free[0] / s_free[-1]) if s_free.size and s_free[-1] > 0 else float("inf")
    return Observability(tuple(names), r, a.shape[0] if n_measurements is None
                         else n_measurements, tuple(names[j] for j in free),
                         tuple(names[j] for j in held), tuple(confounded), lev, s, tol, cond,
                         null)
