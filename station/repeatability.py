"""Repeatability of one unit's calibration: the spread of each parameter across runs
against the sigma the runs reported.

    rep = repeatability([(run_id, table), ...])   # verdict tables of >= 2 runs of a unit
    rep.parameter("kxx").ratio                    # std across runs / mean reported sigma
    rep.as_dict()                                 # the API's JSON (docs/formats.md)

If each run's value is the truth plus an error of the reported sigma, the sample standard
deviation s of K values estimates that sigma: the ratio s / mean(sigma) is near 1 (an
honest sigma); well above 1, the sigmas are too small (or the unit changes between runs);
well below, too large. For K normal samples s is uncertain by about sigma / sqrt(2 (K - 1))
(the standard deviation of a sample standard deviation), so a ratio within
`ratio_tolerance` = 2 / sqrt(2 (K - 1)) of 1 is consistent with an honest sigma at about
two standard deviations. Pure: no I/O; values SI, each row carries its display unit.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass

from station.verdict import Verdict, VerdictTable

#: Fewest runs a spread needs.
MIN_RUNS = 2


@dataclass(frozen=True)
class ParameterSpread:
    """One parameter across the runs that estimated it (value and sigma both present)."""

    name: str
    group: str
    unit: str
    display_unit: str
    display_scale: float
    n: int
    mean: float | None
    std: float | None  # sample standard deviation across the runs (K - 1 in the divisor)
    mean_sigma: float | None  # the mean of the sigmas the runs reported
    ratio: float | None  # std / mean_sigma
    ratio_tolerance: float | None  # 2 / sqrt(2 (n - 1)): two sigma of the ratio if honest

    @property
    def honest(self) -> bool | None:
        """Whether the ratio is within its tolerance of 1 (None: too few runs)."""
        if self.ratio is None or self.ratio_tolerance is None:
            return None
        return abs(self.ratio - 1.0) <= self.ratio_tolerance


@dataclass(frozen=True)
class Repeatability:
    run_ids: tuple[int, ...]
    parameters: tuple[ParameterSpread, ...]

    def parameter(self, name: str) -> ParameterSpread:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"no parameter {name!r} in the repeatability table")

    def as_dict(self) -> dict:
        return {"runs": list(self.run_ids),
                "parameters": [{**asdict(p), "honest": p.honest} for p in self.parameters]}


def ratio_tolerance(n: int) -> float | None:
    """Two standard deviations of s / sigma for n normal samples: 2 / sqrt(2 (n - 1))."""
    return 2.0 / math.sqrt(2.0 * (n - 1)) if n >= MIN_RUNS else None


def repeatability(runs: Iterable[tuple[int, VerdictTable]]) -> Repeatability:
    """The spread of each parameter over `runs` ((run id, its stored verdict table)), in
    the parameter order of the first table. Raises ValueError for fewer than two runs."""
    runs = list(runs)
    if len(runs) < MIN_RUNS:
        raise ValueError(f"repeatability needs at least {MIN_RUNS} runs, got {len(runs)}")
    order: dict[str, None] = {}
    for _, table in runs:
        order.update(dict.fromkeys(p.name for p in table.parameters))
    rows = []
    for name in order:
        found = [t.get(name) for _, t in runs]
        present = [p for p in found if p is not None]
        first = present[0]
        pairs = [(p.value, p.sigma) for p in present
                 if p.value is not None and p.sigma is not None
                 and p.verdict != Verdict.NOT_OBSERVABLE]
        n = len(pairs)
        mean = std = mean_sigma = ratio = None
        if n:
            mean = sum(v for v, _ in pairs) / n
            mean_sigma = sum(s for _, s in pairs) / n
        if n >= MIN_RUNS:
            assert mean is not None and mean_sigma is not None
            std = math.sqrt(sum((v - mean) ** 2 for v, _ in pairs) / (n - 1))
            ratio = std / mean_sigma if mean_sigma > 0 else None
        rows.append(ParameterSpread(name, first.group, first.unit, first.display_unit,
                                    first.display_scale, n, mean, std, mean_sigma, ratio,
                                    ratio_tolerance(n)))
    return Repeatability(tuple(rid for rid, _ in runs), tuple(rows))
