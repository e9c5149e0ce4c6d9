"""Human-readable tables of SRT results (pure: strings out, no I/O)."""

from __future__ import annotations

from collections.abc import Mapping

from station.srt.params import GROUP_OF, GROUPS


def _fmt(v: float | None, scale: float) -> str:
    return "       -" if v is None else f"{v / scale:+10.3f}"


def parameter_table(
    errors: Mapping[str, float],
    sigma: Mapping[str, float | None],
    truth: Mapping[str, float] | None = None,
) -> str:
    """One line per parameter: value and sigma in ppm / urad / ug (and truth, error)."""
    head = f"{'param':<6} {'value':>10} {'sigma':>10}"
    if truth is not None:
        head += f" {'truth':>10} {'error':>10}"
    lines = [head + "  unit"]
    for group in GROUPS:
        lines.append(f"-- {group.title}")
        for name in group.names:
            scale = GROUP_OF[name].display_scale
            line = f"{name:<6} {_fmt(errors[name], scale)} {_fmt(sigma.get(name), scale)}"
            if truth is not None:
                line += f" {_fmt(truth.get(name, 0.0), scale)}"
                line += f" {_fmt(errors[name] - truth.get(name, 0.0), scale)}"
            lines.append(line + f"  {group.display_unit}")
    return "\n".join(lines)
