"""The Allan deviation of a run's stationary data, as drawn on its run page.

    charts = allan_charts(result)    # [] when the result has no noise figures

One chart per triad (gyro in deg/h, accelerometer in ug) against the cluster time tau
on log-log axes: the measured curve of each axis (points, as stored with the result,
`noise.allan`) and the lines fitted to it (docs/srt-math-extensions.md eqs. [24]-[26]):
the random walk N / sqrt(tau) (slope -1/2, read at tau = 1 s as ARW / VRW) and the bias
instability floor B sqrt(2 ln 2 / pi), both per axis, dashed. The specs are those
static/station.js draws with uPlot (`log`: both axes logarithmic).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from station.srt.noise import BI_FACTOR
from station.srt.params import G0

AXES = "xyz"
COLORS = ("#d62728", "#2ca02c", "#1f77b4")
_DEG_H = 180.0 / math.pi * 3600.0  # rad/s -> deg/h

#: triad: (allan key, title, unit, rate -> unit, random walk figure, its -> N in unit
#: sqrt(s), bias instability figure, random walk name)
_TRIADS = (
    ("gyro_radps", "gyro", "deg/h", _DEG_H, "arw_deg_rt_h", 60.0,  # deg/rt(h) -> deg/h rt(s)
     "gyro_bias_instability_deg_h", "ARW"),
    ("accel_mps2", "accelerometer", "ug", 1.0 / (1e-6 * G0), "vrw_mps_rt_h",
     1.0 / 60.0 / (1e-6 * G0),  # m/s/rt(h) -> ug rt(s)
     "accel_bias_instability_ug", "VRW"),
)


def _axes(d: Any) -> dict[str, float] | None:
    if not isinstance(d, Mapping):
        return None
    out = {a: d.get(a) for a in AXES}
    return out if all(isinstance(v, int | float) and math.isfinite(v) for v in out.values()) \
        else None  # type: ignore[return-value]


def allan_charts(result: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    noise = (result or {}).get("noise")
    if not isinstance(noise, Mapping) or not isinstance(noise.get("allan"), Mapping):
        return []
    charts = []
    for key, title, unit, scale, rw_key, rw_to_n, bi_key, rw_name in _TRIADS:
        curve = noise["allan"].get(key)
        if not isinstance(curve, Mapping) or not curve.get("tau_s"):
            continue
        tau = [float(t) for t in curve["tau_s"]]
        adev = curve.get("adev") or {}
        rw, bi = _axes(noise.get(rw_key)), _axes(noise.get(bi_key))
        series, data = [], [tau]
        for a, color in zip(AXES, COLORS, strict=True):
            ys = adev.get(a) or []
            series.append({"label": f"{a} measured", "color": color, "points": True})
            data.append([None if y is None or y <= 0 else y * scale for y in ys])
        for a, color in zip(AXES, COLORS, strict=True):
            if rw is not None and rw[a] > 0:
                n = rw[a] * rw_to_n
                series.append({"label": f"{a} {rw_name} {rw[a]:.3g}", "color": color,
                               "dash": True})
                data.append([n / math.sqrt(t) for t in tau])
            if bi is not None and bi[a] > 0:
                series.append({"label": f"{a} bias instability {bi[a]:.3g}", "color": color,
                               "dash": True})
                data.append([bi[a] * BI_FACTOR] * len(tau))
        bound = bool(noise.get(f"{'gyro' if key == 'gyro_radps' else 'accel'}"
                               "_bias_instability_is_bound"))
        charts.append({
            "id": f"allan-{key.split('_')[0]}", "log": True,
            "title": f"Allan deviation, {title} ({unit})", "x_label": "tau (s)",
            "y_label": unit, "series": series, "data": data,
            "note": ("The curve does not turn up within the data: the bias instability is an "
                     "upper bound (longer stationary windows would reach the floor).")
            if bound else "",
        })
    return charts
