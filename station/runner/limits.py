"""PASS/FAIL judgement of a processed run against the product profile's limits. Pure.

Every failed check becomes one reason, a sentence for people naming the parameter, its
value, the limit and the unit (ppm, urad, ug as in the profile).
"""

from __future__ import annotations

from collections.abc import Mapping

from station.config import Profile
from station.srt.params import GROUP_OF, PARAM_NAMES


def _fmt(name: str, si: float) -> str:
    g = GROUP_OF[name]
    return f"{si / g.display_scale:.3g} {g.display_unit}"


def evaluate(profile: Profile, errors: Mapping[str, float],
             sigma: Mapping[str, float | None], residual_rms_mps2: float) -> tuple[list[str],
                                                                                    dict]:
    """Reasons for FAIL (empty: PASS) and a per-parameter verdict table.

    The table is {name: {"value", "sigma", "max_abs", "max_sigma", "pass"}} in SI units.
    """
    reasons: list[str] = []
    table: dict[str, dict] = {}
    unobservable = [n for n in PARAM_NAMES if sigma.get(n) is None]
    if unobservable:
        reasons.append("not observable with this profile's sequences (add sequences): "
                       + ", ".join(unobservable))
    for n in PARAM_NAMES:
        lim = profile.limits[n]
        v = float(errors[n])
        s = sigma.get(n)
        ok = True
        if s is None:
            table[n] = {"value": v, "sigma": None, "max_abs": lim.max_abs,
                        "max_sigma": lim.max_sigma, "pass": False}
            continue
        if lim.max_abs is not None and abs(v) > lim.max_abs:
            ok = False
            reasons.append(f"{n} = {_fmt(n, v)} exceeds the limit of +/-{_fmt(n, lim.max_abs)}")
        if lim.max_sigma is not None and s > lim.max_sigma:
            ok = False
            reasons.append(f"{n} uncertainty {_fmt(n, s)} exceeds the limit of "
                           f"{_fmt(n, lim.max_sigma)}")
        table[n] = {"value": v, "sigma": s, "max_abs": lim.max_abs,
                    "max_sigma": lim.max_sigma, "pass": ok}
    if profile.residual_rms_max_mps2 is not None and \
            residual_rms_mps2 > profile.residual_rms_max_mps2:
        reasons.append(
            f"fit residual {residual_rms_mps2:.3g} m/s^2 RMS exceeds "
            f"{profile.residual_rms_max_mps2:.3g} m/s^2: the unit does not follow the error "
            "model (loose mounting, temperature drift?)"
        )
    return reasons, table


def evaluate_verification(profile: Profile, calibrated: Mapping[str, float],
                          verified: Mapping[str, float]) -> tuple[list[str], dict[str, float]]:
    """Reasons from the verification pass: errors left after applying the new coefficients
    (verified - calibrated) against `verification` max_abs limits."""
    left = {n: float(verified[n]) - float(calibrated[n]) for n in PARAM_NAMES}
    reasons = []
    for n, lim in profile.verification_max_abs.items():
        if abs(left[n]) > lim:
            reasons.append(f"verification: {n} left {_fmt(n, left[n])} after compensation, "
                           f"limit {_fmt(n, lim)}")
    return reasons, left
