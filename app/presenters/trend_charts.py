"""Charts of one parameter across runs, shaped to the data: points with error bars when
there are few, a histogram when there are many, the limits drawn in both.

    spec = series_chart(points, title=..., unit=...)   # a time series, ±1 sigma bars
    spec = spread_chart(points, title=..., unit=...)   # across units: points or histogram

A spec is the JSON that static/station.js draws with uPlot: `data` (x first), `series`
(`err`: each point's sigma, drawn as a bar; `dash`: a dashed line), `time`
(x is seconds since 1970, shown as dates), `y_range`/`x_range` (so bars and limits are in
view), `lines_x` (vertical lines: a histogram's limits) and `kind` (points, histogram).
Limits are those each run was judged against (its stored verdict row), so a profile
change shows as a step. A limit far beyond every value (the values use less than
`LIMIT_IN_VIEW` of it) is named in `note` instead of squeezing the data into a line.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np

from station.store.trends import TrendPoint

#: Up to this many points a chart shows each with its error bar; more make a histogram.
MAX_POINTS = 30
MAX_BINS = 40
LIMIT_IN_VIEW = 0.1
OUTLIER_Z = 3.0
POINT_COLOR = "#1f77b4"
LIMIT_COLOR = "#b3121b"


@dataclass(frozen=True)
class Spread:
    n: int
    mean: float
    std: float
    min: float
    max: float


def epoch_s(ts: str) -> float:
    """`2026-12-13T19:03:15.123Z` as seconds since 1970 (UTC)."""
    return datetime.fromisoformat(ts.replace("Z", "+00:00")).timestamp()


def _scaled(x: float | None, scale: float) -> float | None:
    return None if x is None else x / scale


def _limits_in_view(values: list[float], limits: list[float]) -> tuple[bool, str]:
    if not limits:
        return False, "no limit in the profile"
    worst = max((abs(v) for v in values), default=0.0)
    lim = min(limits)
    if worst >= LIMIT_IN_VIEW * lim:
        return True, ""
    return False, (f"limit ±{lim:.4g} is beyond this scale: the largest |value| uses "
                   f"{100.0 * worst / lim:.1f} % of it")


def _range(lo: float, hi: float, alone: float | None = None) -> list[float]:
    """[lo, hi] with a margin; `alone`: the half-width around a single value."""
    if hi > lo:
        return [lo - 0.08 * (hi - lo), hi + 0.08 * (hi - lo)]
    pad = alone if alone is not None else max(abs(hi), 1.0) * 0.1
    return [lo - pad, hi + pad]


def points_chart(points: list[TrendPoint], *, title: str, unit: str, scale: float,
                 x_label: str = "run start (UTC)", one_sided: bool = False) -> dict[str, Any]:
    """Each point at its run's start time with a ±1 sigma bar; the limits as lines
    (`one_sided`: a figure that is never negative, such as a noise figure: +limit only)."""
    xs = [epoch_s(p.started_at) for p in points]
    ys = [_scaled(p.value, scale) for p in points]
    sig = [_scaled(p.sigma, scale) for p in points]
    lim = [_scaled(p.max_abs, scale) for p in points]
    values = [y for y in ys if y is not None]
    span = [y + s for y, s in zip(ys, sig, strict=True) if y is not None and s is not None]
    span += [y - s for y, s in zip(ys, sig, strict=True) if y is not None and s is not None]
    span += values
    show, note = _limits_in_view(values, [x for x in lim if x is not None])
    series: list[dict[str, Any]] = [
        {"label": "value ±1σ", "color": POINT_COLOR, "points": True, "err": sig}]
    data: list[list[float | None]] = [xs, ys]
    if show:
        series += [{"label": "limit", "color": LIMIT_COLOR, "dash": True}]
        data += [lim]
        span += [v for v in lim if v is not None]
        if not one_sided:
            series += [{"label": "−limit", "color": LIMIT_COLOR, "dash": True}]
            data += [[None if v is None else -v for v in lim]]
            span += [-v for v in lim if v is not None]
    return {"kind": "points", "title": title, "x_label": x_label, "y_label": unit,
            "time": True, "series": series, "data": data, "note": note,
            "y_range": _range(min(span), max(span)) if span else None,
            "x_range": _range(min(xs), max(xs), alone=43200.0) if xs else None}


def histogram_chart(points: list[TrendPoint], *, title: str, unit: str,
                    scale: float, one_sided: bool = False) -> dict[str, Any]:
    """Counts per bin; the limits as vertical lines when the values come near them."""
    values = np.array([p.value / scale for p in points if p.value is not None])
    edges = np.histogram_bin_edges(values, bins="auto")
    if len(edges) - 1 > MAX_BINS:
        edges = np.histogram_bin_edges(values, bins=MAX_BINS)
    counts, edges = np.histogram(values, bins=edges)
    centers = ((edges[:-1] + edges[1:]) / 2).tolist()
    lims = sorted({p.max_abs / scale for p in points if p.max_abs is not None})
    show, note = _limits_in_view(values.tolist(), lims)
    lo, hi = float(edges[0]), float(edges[-1])
    lines = []
    if show:
        signs = (1,) if one_sided else (1, -1)
        lines = [{"value": s * v, "label": f"{'+' if s > 0 else '−'}limit {v:.4g}",
                  "color": LIMIT_COLOR} for v in lims for s in signs]
        lo, hi = min(lo, -max(lims) if not one_sided else lo), max(hi, max(lims))
    if len(lims) > 1:
        note = (note + "; " if note else "") + (
            f"the runs had different limits ({', '.join(f'±{v:.4g}' for v in lims)})")
    return {"kind": "histogram", "title": title, "x_label": unit, "y_label": "units",
            "time": False, "series": [{"label": "units", "color": "#9467bd", "bars": True}],
            "data": [centers, counts.tolist()], "lines_x": lines, "note": note,
            "x_range": _range(lo, hi), "y_range": [0, float(max(counts.max(), 1)) * 1.1],
            "bin_width": float(edges[1] - edges[0]) if len(edges) > 1 else None}


def spread(points: list[TrendPoint], scale: float) -> Spread | None:
    values = np.array([p.value / scale for p in points if p.value is not None])
    if not len(values):
        return None
    return Spread(len(values), float(values.mean()), float(values.std()),
                  float(values.min()), float(values.max()))


def outliers(points: list[TrendPoint], scale: float, stats: Spread,
             limit: int = 50) -> list[tuple[TrendPoint, float]]:
    """(point, z) of the values beyond OUTLIER_Z standard deviations of the spread."""
    if stats.std <= 0:
        return []
    out = [(p, (p.value / scale - stats.mean) / stats.std) for p in points
           if p.value is not None and abs(p.value / scale - stats.mean) > OUTLIER_Z * stats.std]
    return sorted(out, key=lambda pz: -abs(pz[1]))[:limit]


#: Series one chart can tell apart; more groups are listed in a table only.
MAX_GROUPS = 12
GROUP_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf",
                "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#393b79", "#637939")


def groups_chart(groups: list[tuple[str, list[tuple[float, float | None, float | None]]]],
                 *, title: str, unit: str, scale: float) -> dict[str, Any]:
    """Time series of groups (a station, a model, the fleet): per group its points
    (x seconds since 1970, mean, std) in SI, drawn as the mean with ±1 std bars, at most
    MAX_GROUPS of them."""
    xs = sorted({x for _, pts in groups for x, _, _ in pts})
    index = {x: i for i, x in enumerate(xs)}
    data: list[list[float | None]] = [list(xs)]
    series = []
    for (label, pts), color in zip(groups[:MAX_GROUPS], GROUP_COLORS, strict=False):
        ys: list[float | None] = [None] * len(xs)
        err: list[float | None] = [None] * len(xs)
        for x, mean, std in pts:
            ys[index[x]] = _scaled(mean, scale)
            err[index[x]] = _scaled(std, scale)
        data.append(ys)
        series.append({"label": label, "color": color, "points": True, "err": err})
    return {"kind": "groups", "title": title, "x_label": "period start (UTC)",
            "y_label": unit, "time": True, "series": series, "data": data}
