"""A sequence attempt's quality as people read it: the few figures that matter, in units.

    q = sequence_quality(attempt, residual=seq_of_result, stillness=profile_stillness)
    q.mark              # "ok" or "warning"
    q.figures           # [Figure]: still windows, samples, fit residual, tilt
    q.details           # every stored figure, in units, for the <details> of the row

Marks are reading aids on the run page, not verdicts (the run's verdict table is
station.verdict's): a window the runner found not still (its stored flag), a sequence
whose measurements the solution misses by more than `RESIDUAL_WARN_SIGMA` of their
noise (an outlier of the fit: slipped unit, disturbed fixture), or a start orientation
more than `TILT_WARN_RAD` from nominal (about 1 degree: the unit sits crooked in its
mount, or the fixture's angles are wrong). The stored quality record is described in
docs/formats.md section 2 (`quality`) and by station/runner/step.py (`start_window`,
`end_window`, `samples`, `measure`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

RESIDUAL_WARN_SIGMA = 3.0
TILT_WARN_RAD = 0.02
_RAD_TO_DEG = 180.0 / math.pi
_G0 = 9.80665


@dataclass(frozen=True)
class Figure:
    label: str
    text: str  # value with its unit
    ok: bool | None = None  # None: shown without a mark
    note: str = ""  # why it is marked
    hint: str = ""  # what it is compared with (shown on hover)


@dataclass(frozen=True)
class SequenceQuality:
    figures: tuple[Figure, ...]
    details: tuple[tuple[str, str], ...]

    @property
    def warnings(self) -> list[Figure]:
        return [f for f in self.figures if f.ok is False]

    @property
    def mark(self) -> str:
        return "warning" if self.warnings else "ok"


def _g(x: Any, digits: int = 3) -> str:
    return "-" if x is None else f"{float(x):.{digits}g}"


def _vec(v: Any, scale: float, digits: int = 3) -> str:
    if not isinstance(v, list | tuple):
        return "-"
    return ", ".join("-" if x is None else f"{float(x) * scale:.{digits}g}" for x in v)


def _window(name: str, w: Mapping[str, Any], limits: Mapping[str, Any]) -> Figure:
    rate, spread = w.get("max_rate_dps"), w.get("accel_spread_mps2")
    text = f"rate {_g(rate, 2)} °/s, spread {_g(None if spread is None else spread * 1e3, 2)} mm/s²"
    lim_rate, lim_spread = limits.get("max_rate_dps"), limits.get("max_accel_std_mps2")
    limit = ""
    if lim_rate is not None and lim_spread is not None:
        limit = f"limits {_g(lim_rate, 2)} °/s, {_g(float(lim_spread) * 1e3, 2)} mm/s²"
    still = w.get("still")
    moved = still is not None and not still
    return Figure(f"{name} window still", text, None if still is None else bool(still),
                  f"the unit moved during the {name} window ({limit or 'see the profile'})"
                  if moved else "", limit)


def _residual(residual: Mapping[str, Any] | None) -> Figure | None:
    if not residual:
        return None
    r, s = residual.get("residual_mps2"), residual.get("sigma_mps2")
    if not r or not s:
        return None
    ratios = [abs(a) / b for a, b in zip(r, s, strict=False)
              if a is not None and b is not None and b > 0]
    if not ratios:
        return None
    worst = max(ratios)
    ok = worst <= RESIDUAL_WARN_SIGMA
    return Figure("fit residual", f"{worst:.2g} σ (largest of its {len(ratios)} measurements)",
                  ok, "" if ok else f"the solution misses this sequence by more than "
                                    f"{RESIDUAL_WARN_SIGMA:g} σ of its noise")


def sequence_quality(attempt: Mapping[str, Any], *,
                     residual: Mapping[str, Any] | None = None,
                     stillness: Mapping[str, Any] | None = None) -> SequenceQuality:
    """`attempt`: a sequence_results row (decoded quality); `residual`: this attempt's
    entry of the result's `sequences` (residual_mps2, sigma_mps2) when the solution used
    it; `stillness`: the run profile's [stillness] table."""
    q = attempt.get("quality") or {}
    m = q.get("measure") or {}
    limits = stillness or {}
    figures: list[Figure] = []
    for name, key in (("start", "start_window"), ("end", "end_window")):
        if isinstance(q.get(key), Mapping):
            figures.append(_window(name, q[key], limits))
    if q.get("samples") is not None:
        dt = m.get("sample_interval_s")
        text = f"{int(q['samples'])}"
        if dt:
            text += f" ({float(q['samples']) * float(dt):.1f} s at {1.0 / float(dt):.0f} Hz)"
        figures.append(Figure("samples", text))
    res = _residual(residual)
    if res is not None:
        figures.append(res)
    tilt = m.get("tilt_from_nominal_rad")
    if tilt is not None:
        ok = float(tilt) <= TILT_WARN_RAD
        figures.append(Figure("tilt from nominal", f"{float(tilt) * 1e3:.2g} mrad", ok,
                              "" if ok else "the start orientation is more than "
                                            f"{TILT_WARN_RAD * _RAD_TO_DEG:.1f}° from nominal: "
                                            "check the mounting"))
    return SequenceQuality(tuple(figures), _details(q, m))


def _details(q: Mapping[str, Any], m: Mapping[str, Any]) -> tuple[tuple[str, str], ...]:
    """Every stored figure, in units people use."""
    out: list[tuple[str, str]] = []
    for key in ("start_window", "end_window"):
        w = q.get(key)
        if isinstance(w, Mapping):
            out.append((f"{key.replace('_', ' ')}: samples", _g(w.get("samples"), 6)))
    known = {
        "start_window_samples": ("start window samples", 1.0, "", 6),
        "end_window_samples": ("end window samples", 1.0, "", 6),
        "sample_interval_s": ("sample interval", 1e3, "ms", 4),
        "start_max_rate_radps": ("start window largest rate deviation", _RAD_TO_DEG, "°/s", 3),
        "end_max_rate_radps": ("end window largest rate deviation", _RAD_TO_DEG, "°/s", 3),
        "end_window_rotation_rad": ("rotation during the end window", 1e6, "µrad", 3),
        "tilt_from_nominal_rad": ("tilt from nominal", 1e3, "mrad", 3),
        "gravity_residual_mps2": ("|specific force| − g", 1e6 / _G0, "µg", 4),
        "heading_error_rad": ("heading error", 1e3, "mrad", 3),
        "heading_sigma_rad": ("heading sigma", 1e3, "mrad", 3),
    }
    vectors = {
        "gyro_noise_radps": ("gyro noise per sample (x, y, z)", _RAD_TO_DEG, "°/s"),
        "accel_noise_mps2": ("accelerometer noise per sample (x, y, z)", 1e3, "mm/s²"),
        "start_window_gyro_bias_radps": ("gyro bias of the start window (x, y, z)",
                                         _RAD_TO_DEG * 3600.0, "°/h"),
    }
    for key, value in m.items():
        if key == "samples":
            continue
        if key in known and isinstance(value, int | float) and not isinstance(value, bool):
            label, scale, unit, digits = known[key]
            out.append((label, f"{float(value) * scale:.{digits}g} {unit}".rstrip()))
        elif key in vectors:
            label, scale, unit = vectors[key]
            out.append((label, f"{_vec(value, scale)} {unit}"))
        else:  # a figure this page does not know yet: shown as stored (SI)
            out.append((key.replace("_", " "), _vec(value, 1.0) if isinstance(value, list)
                        else str(value)))
    return tuple(out)
