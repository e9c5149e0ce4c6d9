"""The summary at the top of a run page: result, reasons, how close it came to its limits,
how well the model fits, and how clean the data were.

Everything comes from what the run stored: the verdict table (station.verdict), the
processing result (chi-square, p-value, the sigma scale factor when the processing
widened the sigmas) and the counts of station.store.data_quality. The closest approach
to a limit is the stored value over the stored limit of each row: a reading aid beside
the verdicts, which stay those of the table.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from station.mes.records import fit_consistency
from station.store.data_quality import DataQuality
from station.verdict import CheckVerdict, ParameterVerdict, VerdictTable


@dataclass(frozen=True)
class NearLimit:
    """One parameter's largest use of a limit: |value| / max_abs or sigma / max_sigma."""

    row: ParameterVerdict
    of: str  # "value" or "sigma"
    fraction: float

    @property
    def shown(self) -> float | None:
        return self.row.display(abs(self.row.value) if self.of == "value" and
                                self.row.value is not None else self.row.sigma)

    @property
    def limit(self) -> float | None:
        return self.row.display(self.row.max_abs if self.of == "value" else self.row.max_sigma)


@dataclass(frozen=True)
class FitConsistency:
    chi2: float | None
    dof: int | None
    p_value: float | None
    consistent: bool | None
    sigma_scale: float | None  # None: the result has none (or it is 1)
    residual: CheckVerdict | None  # the table's fit residual RMS check
    birge_ratio: float | None = None  # sqrt(chi2 / dof), shown when the fit is inconsistent


@dataclass(frozen=True)
class RunSummary:
    label: str  # PASS, FAIL, ABORTED, running, interrupted
    reasons: tuple[str, ...]
    worst_value: NearLimit | None
    worst_sigma: NearLimit | None
    fit: FitConsistency | None
    quality: DataQuality
    needs_approval: tuple[CheckVerdict, ...]
    judged: bool


def _worst(table: VerdictTable, of: str) -> NearLimit | None:
    best: NearLimit | None = None
    for p in table.parameters:
        x, lim = (p.value, p.max_abs) if of == "value" else (p.sigma, p.max_sigma)
        if x is None or lim is None or lim <= 0:
            continue
        near = NearLimit(p, of, abs(x) / lim)
        if best is None or near.fraction > best.fraction:
            best = near
    return best


def _number(x: Any) -> float | None:
    return None if x is None or isinstance(x, bool) else float(x)


def _fit(result: Mapping[str, Any], table: VerdictTable | None) -> FitConsistency | None:
    residual = next((c for c in table.checks if c.name == "residual_rms"), None) \
        if table is not None else None
    if not result and residual is None:
        return None
    fit = fit_consistency(dict(result)) or {}  # the MES record's `fit`, from the result
    scale = _number(fit.get("sigma_scale"))
    dof = fit.get("dof")
    return FitConsistency(
        chi2=_number(fit.get("chi2")), dof=None if dof is None else int(dof),
        p_value=_number(fit.get("p_value")), consistent=fit.get("consistent"),
        sigma_scale=None if scale is None or scale == 1.0 else scale, residual=residual,
        birge_ratio=_number(fit.get("birge_ratio")))


def run_summary(run: Mapping[str, Any], table: VerdictTable | None,
                quality: DataQuality) -> RunSummary:
    """`run`: the run's row (station.store.queries.run) with its decoded `result`."""
    result = run.get("result") or {}
    return RunSummary(
        label=str(run["label"]), reasons=tuple(run.get("reasons") or ()),
        worst_value=_worst(table, "value") if table is not None else None,
        worst_sigma=_worst(table, "sigma") if table is not None else None,
        fit=_fit(result, table), quality=quality,
        needs_approval=tuple(table.needs_approval) if table is not None else (),
        judged=table is None or table.judged)
