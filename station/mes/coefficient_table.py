"""The coefficient set as a flat table (name, value, sigma, unit) for loading into an IMU.

The set is `CoefficientSet.as_dict()` (station/srt/compensation.py): per triad a 3x3
matrix M = I + E, an asymmetry vector and a bias vector. Names are `triad.quantity.axes`,
e.g. `gyro.matrix.xy`, `accel.bias.z`. The sigma of an entry is that of the SRT parameter
estimated for it (docs/srt-math.md section 5): a gyro off-diagonal entry is nu_ij / 2 [10], so its
sigma is sigma(n_ij) / 2; gyro biases are not SRT parameters and have no sigma here.
Values are written with `repr`, the shortest text that parses back to the same float.
Each entry also names that parameter and carries its verdict from the run's stored verdict
table (station.verdict), so the table the IMU loads says whether each entry passed.
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

_AX = "xyz"
CSV_COLUMNS = ("name", "value", "sigma", "unit", "parameter", "verdict")


class CoefficientTableError(ValueError):
    """The stored coefficient set does not have the documented shape."""


def _sigma_name(triad: str, quantity: str, axes: str) -> tuple[str | None, float]:
    """(SRT parameter whose sigma applies, factor) for one table entry."""
    if quantity == "matrix":
        i, j = axes
        if i == j:
            return (f"k{i * 2}" if triad == "gyro" else f"l{i * 2}"), 1.0
        if triad == "gyro":
            pair = next(p for p in ("xy", "yz", "zx") if set(p) == {i, j})
            return f"n{pair}", 0.5
        return f"m{i}{j}", 1.0
    if quantity == "asym":
        return (f"k{axes * 3}" if triad == "gyro" else f"l{axes * 3}"), 1.0
    if quantity == "bias" and triad == "accel":
        return f"l{axes}", 1.0
    return None, 1.0


_UNITS = {("gyro", "bias"): "rad/s", ("accel", "bias"): "m/s^2"}


def coefficient_table(values: Any, sigma: dict[str, Any] | None,
                      verdicts: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """Rows {name, value, sigma, unit, parameter, verdict} of a stored coefficient set,
    gyro first; `verdicts` {parameter: verdict} as stored with the set."""
    if not isinstance(values, dict):
        raise CoefficientTableError("coefficient set is not an object with gyro and accel triads")
    sigma = sigma or {}
    verdicts = verdicts or {}
    rows: list[dict[str, Any]] = []
    for triad in ("gyro", "accel"):
        t = values.get(triad)
        if not isinstance(t, dict):
            raise CoefficientTableError(f"coefficient set has no {triad!r} triad")
        for quantity in ("matrix", "asym", "bias"):
            data = t.get(quantity)
            if quantity == "matrix":
                if not (isinstance(data, list) and len(data) == 3
                        and all(isinstance(r, list) and len(r) == 3 for r in data)):
                    raise CoefficientTableError(f"{triad}.matrix is not 3x3")
                entries = [(_AX[i] + _AX[j], data[i][j]) for i in range(3) for j in range(3)]
            else:
                if not (isinstance(data, list) and len(data) == 3):
                    raise CoefficientTableError(f"{triad}.{quantity} is not 3 numbers")
                entries = [(_AX[i], data[i]) for i in range(3)]
            for axes, v in entries:
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                    raise CoefficientTableError(f"{triad}.{quantity}.{axes} is not a number")
                pname, factor = _sigma_name(triad, quantity, axes)
                s = sigma.get(pname) if pname else None
                ok = isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s)
                rows.append(
                    {
                        "name": f"{triad}.{quantity}.{axes}",
                        "value": float(v),
                        "sigma": float(s) * factor if ok else None,
                        "unit": _UNITS.get((triad, quantity), "1"),
                        "parameter": pname,
                        "verdict": verdicts.get(pname) if pname else None,
                    }
                )
    return rows


def table_to_csv(rows: list[dict[str, Any]]) -> str:
    """CSV text with a header line; floats as repr (exact round trip), no sigma as empty."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow(
            [
                r["name"],
                repr(float(r["value"])),
                "" if r["sigma"] is None else repr(float(r["sigma"])),
                r["unit"],
                r["parameter"] or "",
                r["verdict"] or "",
            ]
        )
    return buf.getvalue()
