"""Human-readable tables of SRT results (pure: strings out, no I/O)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from station.srt.noise import NoiseFigures
from station.srt.observability import Observability
from station.srt.params import ALL_GROUPS, GROUP_OF


def _fmt(v: float | None, scale: float) -> str:
    return "       -" if v is None else f"{v / scale:+10.3f}"


def parameter_table(
    errors: Mapping[str, float],
    sigma: Mapping[str, float | None],
    truth: Mapping[str, float] | None = None,
) -> str:
    """One line per parameter: value and sigma in ppm / urad / ug / deg/h/g (and truth,
    error); the g-sensitivity group only when `errors` has it."""
    head = f"{'param':<6} {'value':>10} {'sigma':>10}"
    if truth is not None:
        head += f" {'truth':>10} {'error':>10}"
    lines = [head + "  unit"]
    for group in ALL_GROUPS:
        if not all(n in errors for n in group.names):
            continue
        lines.append(f"-- {group.title}")
        for name in group.names:
            scale = GROUP_OF[name].display_scale
            line = f"{name:<6} {_fmt(errors[name], scale)} {_fmt(sigma.get(name), scale)}"
            if truth is not None:
                line += f" {_fmt(truth.get(name, 0.0), scale)}"
                line += f" {_fmt(errors[name] - truth.get(name, 0.0), scale)}"
            lines.append(line + f"  {group.display_unit}")
    return "\n".join(lines)


def _display(name: str, si: float) -> str:
    g = GROUP_OF[name]
    return f"{si / g.display_scale:.4g} {g.display_unit}"


def observability_lines(obs: Observability | None,
                        held_prior_sigma: Mapping[str, float] | None = None) -> list[str]:
    """What the sequences cannot separate, in words: the held parameters (with the prior
    sigma carried into the others) and the combinations the estimates really are."""
    if obs is None or obs.complete:
        return []
    prior = held_prior_sigma or {}
    held = ", ".join(f"{n} (prior sigma {_display(n, prior[n])})" if n in prior else n
                     for n in obs.held)
    out = [f"not observable from these sequences, held at the input coefficients: {held}"]
    out += [f"  {c.parameter}: only {c.combination} is seen" for c in obs.confounded]
    return out


def fit_line(chi2: float, dof: int, p_value: float, consistent: bool, birge_ratio: float,
             sigma_scale: float) -> str:
    """The chi-square test against the noise model and how much the sigmas were widened."""
    verdict = "consistent with the noise model" if consistent else (
        f"INCONSISTENT with the noise model (Birge ratio {birge_ratio:.3g}): sigmas widened "
        f"by {sigma_scale:.3g} on average")
    return f"chi2 {chi2:.4g} on {dof} dof (p = {p_value:.3g}): {verdict}"


def noise_table(noise: NoiseFigures | None) -> str:
    """The unit's noise figures per axis (Allan deviation of the stationary windows)."""
    if noise is None:
        return "noise figures: not available"
    rows: Sequence[tuple[str, object, str, bool]] = (
        ("angle random walk", noise.arw_deg_rt_h, "deg/sqrt(h)", False),
        ("velocity random walk", noise.vrw_mps_rt_h, "m/s/sqrt(h)", False),
        ("gyro bias instability", noise.gyro_bias_instability_deg_h, "deg/h",
         noise.gyro_bias_instability_bound),
        ("accel bias instability", noise.accel_bias_instability_ug, "ug",
         noise.accel_bias_instability_bound),
    )
    lines = [f"noise figures (Allan deviation of the stationary windows, clusters up to "
             f"{noise.max_cluster_s:.3g} s):  {'x':>9} {'y':>9} {'z':>9}"]
    for title, v, unit, bound in rows:
        vals = " ".join(f"{float(x):9.4g}" for x in v)  # type: ignore[attr-defined]
        note = "  (upper bound: windows too short for the floor)" if bound else ""
        lines.append(f"  {title:<24} {vals}  {unit}{note}")
    return "\n".join(lines)
