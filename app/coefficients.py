"""The coefficient table of a run: each parameter's value, sigma, limit and verdict."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from station.config import ConfigError, profile_from_dict
from station.srt.params import GROUP_OF, PARAM_NAMES


@dataclass(frozen=True)
class CoefficientRow:
    name: str
    group: str
    unit: str  # display unit: ppm, urad, ug
    value: float | None  # display units
    sigma: float | None
    max_abs: float | None
    max_sigma: float | None
    verdict: str  # PASS, FAIL or "-" (no limit)
    reason: str


def limits_of(profile_body: dict[str, Any] | None) -> tuple[dict[str, Any], str]:
    """{name: Limit} from the profile the run used, and a note when there are none."""
    if not profile_body:
        return {}, "The run recorded no profile, so no limits are shown."
    try:
        return profile_from_dict(profile_body, "the run's profile").limits, ""
    except ConfigError as e:
        return {}, f"The run's profile cannot be read by this software ({e}); no limits shown."


def coefficient_rows(
    errors: dict[str, float] | None, sigma: dict[str, float | None] | None, limits: dict[str, Any]
) -> list[CoefficientRow]:
    rows = []
    errors = errors or {}
    sigma = sigma or {}
    for name in PARAM_NAMES:
        g = GROUP_OF[name]
        s = g.display_scale
        value = errors.get(name)
        sig = sigma.get(name)
        lim = limits.get(name)
        max_abs = getattr(lim, "max_abs", None)
        max_sigma = getattr(lim, "max_sigma", None)
        reasons = []
        if value is not None and max_abs is not None and abs(value) > max_abs:
            reasons.append(f"|value| above {max_abs / s:g} {g.display_unit}")
        if sig is not None and max_sigma is not None and sig > max_sigma:
            reasons.append(f"sigma above {max_sigma / s:g} {g.display_unit}")
        checked = max_abs is not None or max_sigma is not None
        verdict = ("FAIL" if reasons else "PASS") if checked and value is not None else "-"
        rows.append(CoefficientRow(
            name=name, group=g.title, unit=g.display_unit,
            value=None if value is None else value / s,
            sigma=None if sig is None else sig / s,
            max_abs=None if max_abs is None else max_abs / s,
            max_sigma=None if max_sigma is None else max_sigma / s,
            verdict=verdict, reason="; ".join(reasons),
        ))
    return rows
