"""The coefficient table of a run as the pages show it: the stored verdicts, in display units.

Nothing is judged here: the rows come from the verdict table the runner (or re-processing)
made with station.verdict and stored with the coefficient set.
"""

from __future__ import annotations

from dataclasses import dataclass

from station.srt.params import GROUPS
from station.verdict import CheckVerdict, Verdict, VerdictTable

_GROUP_TITLE = {g.key: g.title for g in GROUPS}

#: How each verdict reads on a page (and the CSS class `verdict-<label>` it gets).
LABELS = {
    Verdict.PASS: "PASS",
    Verdict.FAIL: "FAIL",
    Verdict.NOT_OBSERVABLE: "NOT OBSERVABLE",
    Verdict.NO_LIMIT: "no limit",
    Verdict.NOT_JUDGED: "not judged",
}
#: Verdicts shown as a failure (red row).
FAILING = (Verdict.FAIL, Verdict.NOT_OBSERVABLE)


def verdict_label(verdict: str) -> str:
    """How a stored verdict reads on a page."""
    return LABELS[Verdict(verdict)]


def group_title(key: str) -> str:
    return _GROUP_TITLE.get(key, key)


@dataclass(frozen=True)
class CoefficientRow:
    name: str
    group: str
    unit: str  # display unit: ppm, urad, ug
    value: float | None  # display units
    sigma: float | None
    max_abs: float | None
    max_sigma: float | None
    verdict: str  # LABELS
    failing: bool
    reason: str


def coefficient_rows(table: VerdictTable) -> list[CoefficientRow]:
    return [
        CoefficientRow(
            name=p.name, group=group_title(p.group), unit=p.display_unit,
            value=p.display(p.value), sigma=p.display(p.sigma), max_abs=p.display(p.max_abs),
            max_sigma=p.display(p.max_sigma), verdict=LABELS[p.verdict],
            failing=p.verdict in FAILING, reason=p.reason)
        for p in table.parameters
    ]


def check_rows(table: VerdictTable) -> list[tuple[CheckVerdict, str]]:
    """(check, label) of the run-level checks."""
    return [(c, LABELS[c.verdict]) for c in table.checks]
