"""The verdict of a run: one typed table, judged once, stored, and read by every view.

    table = judge(profile, result)                   # after processing (runner, re-process)
    table = judge(profile, result, verification_left=left)   # with the verification pass
    table.passed, table.reasons                      # the outcome and its reasons
    table.parameter("kxx").verdict                   # Verdict.PASS, FAIL, NOT_OBSERVABLE, ...
    text = json.dumps(table.as_dict())               # stored with the coefficient set
    VerdictTable.from_dict(json.loads(text))         # what the run page, the MES record,
                                                     # the coefficient downloads and
                                                     # `calibrate --json` read

One row per parameter present in the result (today the 24 SRT parameters of
docs/srt-math.md section 5; more when the computation estimates more), and one row per
run-level check (the fit residual RMS limit, the chi-square consistency of the fit, the
unit's noise figures against the profile's noise limits, the verification pass). A parameter the
profile's sequences cannot observe (no sigma) is `not_observable` and blocks PASS: its
coefficient is held at zero, not calibrated. A parameter without any limit is `no_limit`.
A check's failure either fails the run or, when its `on_fail` says so, asks for an
engineer's approval: the run does not pass until an engineer approves, and approving is
judging again with `approved_by` (the row keeps its failure and names the approver). The
overall outcome and its reasons are derived from the rows, so
they can never disagree with them. Pure: no I/O; values are SI, each row carries its
display unit and scale so that a reader needs no parameter registry.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any, Protocol

from station.config import NOISE_LIMITS, OnFail
from station.srt.params import GROUP_OF

if TYPE_CHECKING:
    from station.config import Profile

#: Version of the serialised table (`as_dict`); readers accept this one and older.
TABLE_VERSION = 1

#: Shown where a coefficient set was stored before verdicts were (databases before 0002).
NOT_JUDGED_REASON = "not judged (recorded before verdicts were stored)"


class Verdict(StrEnum):
    PASS = "pass"
    FAIL = "fail"
    NOT_OBSERVABLE = "not_observable"  # the sequences cannot separate it: no sigma
    NO_LIMIT = "no_limit"  # measured, but the profile sets no limit
    NOT_JUDGED = "not_judged"  # stored before verdicts were: see NOT_JUDGED_REASON


class Solution(Protocol):
    """What the judge reads of a processing result (station.srt.pipeline.ProcessResult)."""

    @property
    def errors(self) -> Mapping[str, float]: ...
    @property
    def sigma(self) -> Mapping[str, float | None]: ...
    @property
    def residual_rms_mps2(self) -> float: ...
    # Also read when present (getattr): chi2, dof, p_value, consistent, birge_ratio,
    # sigma_scale (the chi-square test of the fit) and noise (NoiseFigures or its dict).


@dataclass(frozen=True)
class ParameterVerdict:
    """One estimated parameter against its limits. SI units throughout:
    value / display_scale is the value in display_unit (ppm, urad, ug, ...)."""

    name: str
    group: str
    unit: str
    display_unit: str
    display_scale: float
    value: float | None
    sigma: float | None
    max_abs: float | None
    max_sigma: float | None
    verdict: Verdict
    reason: str

    def display(self, x: float | None) -> float | None:
        return None if x is None else x / self.display_scale


@dataclass(frozen=True)
class CheckVerdict:
    """One run-level check: a figure of the whole run against its limit, in `unit` (SI;
    the noise figures in their customary deg/rt(h), m/s/rt(h), deg/h and ug)."""

    name: str  # "residual_rms", "verification.kxx", ...
    title: str  # for people: "fit residual RMS"
    unit: str
    value: float | None
    limit: float | None
    verdict: Verdict
    reason: str
    on_fail: OnFail = OnFail.FAIL
    approved_by: str | None = None  # who approved this failed `approval` row, if anyone

    @property
    def awaits_approval(self) -> bool:
        return self.verdict == Verdict.FAIL and self.on_fail == OnFail.APPROVAL \
            and not self.approved_by


@dataclass(frozen=True)
class VerdictTable:
    parameters: tuple[ParameterVerdict, ...]
    checks: tuple[CheckVerdict, ...] = ()
    version: int = TABLE_VERSION
    _index: dict[str, ParameterVerdict] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {p.name: p for p in self.parameters})

    # -- the outcome, derived from the rows -------------------------------------------

    @property
    def judged(self) -> bool:
        return not any(p.verdict == Verdict.NOT_JUDGED for p in self.parameters)

    def _blocking(self) -> list[ParameterVerdict | CheckVerdict]:
        rows: list[ParameterVerdict | CheckVerdict] = [
            p for p in self.parameters if p.verdict in (Verdict.FAIL, Verdict.NOT_OBSERVABLE)]
        rows += [c for c in self.checks if c.verdict == Verdict.FAIL and c.on_fail == OnFail.FAIL]
        return rows

    @property
    def passed(self) -> bool | None:
        """True: PASS; False: FAIL (or waiting for an approval); None: not judged."""
        if not self.judged:
            return None
        return not self._blocking() and not self.needs_approval

    @property
    def needs_approval(self) -> list[CheckVerdict]:
        """Failed checks that an engineer may approve and nobody has yet (the run passes
        only once approved)."""
        return [c for c in self.checks if c.awaits_approval]

    @property
    def awaiting_approval(self) -> bool:
        """The run fails only on rows an engineer may approve: approving would pass it."""
        return self.judged and not self._blocking() and bool(self.needs_approval)

    @property
    def reasons(self) -> list[str]:
        """Why the run fails (empty: it passes): one sentence per failed row, the
        unobservable parameters named together first."""
        unobservable = [p.name for p in self.parameters if p.verdict == Verdict.NOT_OBSERVABLE]
        out = []
        if unobservable:
            out.append("not observable with this profile's sequences (add sequences): "
                       + ", ".join(unobservable))
        out += [p.reason for p in self.parameters if p.verdict == Verdict.FAIL]
        out += [c.reason for c in self.checks
                if c.verdict == Verdict.FAIL and (c.on_fail == OnFail.FAIL or c.awaits_approval)]
        return out

    # -- lookups ------------------------------------------------------------------------

    def parameter(self, name: str) -> ParameterVerdict:
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"the verdict table has no parameter {name!r}") from None

    def get(self, name: str) -> ParameterVerdict | None:
        return self._index.get(name)

    def verdicts(self) -> dict[str, str]:
        """{parameter or check name: verdict} of every row."""
        out = {p.name: str(p.verdict) for p in self.parameters}
        out.update({c.name: str(c.verdict) for c in self.checks})
        return out

    # -- storage ------------------------------------------------------------------------

    def as_dict(self) -> dict[str, Any]:
        """The versioned JSON form stored with the coefficient set (docs/formats.md)."""
        return {
            "version": self.version,
            "passed": self.passed,
            "reasons": self.reasons,
            "parameters": [_row_dict(p) for p in self.parameters],
            "checks": [_row_dict(c) for c in self.checks],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VerdictTable:
        """Read a stored table; raises ValueError naming what is wrong."""
        if not isinstance(d, Mapping):
            raise ValueError("a verdict table must be a JSON object")
        version = d.get("version")
        if not isinstance(version, int) or isinstance(version, bool) or \
                not 1 <= version <= TABLE_VERSION:
            raise ValueError(f"verdict table version {version!r} is not supported "
                             f"(this software reads 1 to {TABLE_VERSION})")
        try:
            params = tuple(ParameterVerdict(**{**_known(ParameterVerdict, p),
                                               "verdict": Verdict(p["verdict"])})
                           for p in d.get("parameters", ()))
            checks = tuple(CheckVerdict(**{**_known(CheckVerdict, c),
                                           "verdict": Verdict(c["verdict"]),
                                           "on_fail": OnFail(c.get("on_fail", "fail"))})
                           for c in d.get("checks", ()))
        except (TypeError, ValueError, KeyError) as e:
            raise ValueError(f"verdict table row is not readable: {e}") from None
        return cls(params, checks, version)


def _known(cls: type, d: Mapping[str, Any]) -> dict[str, Any]:
    """The fields of `cls` in a stored row: fields a newer version added are skipped."""
    if not isinstance(d, Mapping):
        raise TypeError("a row must be a JSON object")
    return {k: v for k, v in d.items() if k in cls.__dataclass_fields__}


def _row_dict(row: ParameterVerdict | CheckVerdict) -> dict[str, Any]:
    d = {k: getattr(row, k) for k in row.__dataclass_fields__}
    return {k: (str(v) if isinstance(v, StrEnum) else v) for k, v in d.items()}


# -- the judge --------------------------------------------------------------------------


def _number(x: Any) -> float | None:
    if x is None or isinstance(x, bool):
        return None
    f = float(x)
    return f if math.isfinite(f) else None


def _units(name: str) -> tuple[str, str, str, float]:
    """(group, SI unit, display unit, display scale) of a parameter."""
    g = GROUP_OF.get(name)
    if g is None:  # a parameter this software has no group for: shown in SI
        return "other", "", "", 1.0
    return g.key, g.unit, g.display_unit, g.display_scale


def _fmt(x: float, unit: str, scale: float) -> str:
    return f"{x / scale:.3g} {unit}".rstrip()


def judge_parameter(name: str, value: float | None, sigma: float | None,
                    max_abs: float | None, max_sigma: float | None) -> ParameterVerdict:
    """One parameter's row. value, sigma and limits in SI; None: absent."""
    group, unit, dunit, scale = _units(name)
    value, sigma = _number(value), _number(sigma)

    def row(verdict: Verdict, reason: str) -> ParameterVerdict:
        return ParameterVerdict(name, group, unit, dunit, scale, value, sigma, max_abs,
                                max_sigma, verdict, reason)

    if sigma is None or value is None:
        return row(Verdict.NOT_OBSERVABLE,
                   f"{name} is not observable with this profile's sequences: it is held at "
                   "zero, not calibrated (add sequences that excite it)")
    if max_abs is None and max_sigma is None:
        return row(Verdict.NO_LIMIT, f"{name} has no limit in the profile")
    failed, met = [], []
    if max_abs is not None:
        text = f"+/-{_fmt(max_abs, dunit, scale)}"
        if abs(value) > max_abs:
            failed.append(f"{name} = {_fmt(value, dunit, scale)} exceeds the limit of {text}")
        else:
            met.append(f"{name} = {_fmt(value, dunit, scale)} is within {text}")
    if max_sigma is not None:
        text = _fmt(max_sigma, dunit, scale)
        if sigma > max_sigma:
            failed.append(f"{name} uncertainty {_fmt(sigma, dunit, scale)} exceeds the limit "
                          f"of {text}")
        else:
            met.append(f"uncertainty {_fmt(sigma, dunit, scale)} within {text}")
    if failed:
        return row(Verdict.FAIL, "; ".join(failed))
    return row(Verdict.PASS, ", ".join(met))


def residual_check(residual_rms_mps2: float | None, limit: float | None) -> CheckVerdict:
    value = _number(residual_rms_mps2)
    title = "fit residual RMS"
    if limit is None:
        return CheckVerdict("residual_rms", title, "m/s^2", value, None, Verdict.NO_LIMIT,
                            "the profile sets no limit on the fit residual")
    if value is None:
        return CheckVerdict("residual_rms", title, "m/s^2", None, limit, Verdict.FAIL,
                            "the fit gave no residual RMS to check")
    if value > limit:
        return CheckVerdict(
            "residual_rms", title, "m/s^2", value, limit, Verdict.FAIL,
            f"fit residual {value:.3g} m/s^2 RMS exceeds {limit:.3g} m/s^2: the unit does "
            "not follow the error model (loose mounting, temperature drift?)")
    return CheckVerdict("residual_rms", title, "m/s^2", value, limit, Verdict.PASS,
                        f"fit residual {value:.3g} m/s^2 RMS within {limit:.3g} m/s^2")


def verification_checks(limits: Mapping[str, float],
                        left: Mapping[str, float]) -> list[CheckVerdict]:
    """The verification pass: the errors left after applying the new coefficients
    (verified - calibrated, SI) against the profile's `verification` max_abs limits."""
    out = []
    for name, lim in limits.items():
        _, unit, dunit, scale = _units(name)
        v = _number(left.get(name))
        title = f"{name} left after compensation"
        if v is None:
            out.append(CheckVerdict(f"verification.{name}", title, unit, None, lim,
                                    Verdict.NOT_OBSERVABLE,
                                    f"verification: {name} was not measured again"))
        elif abs(v) > lim:
            out.append(CheckVerdict(
                f"verification.{name}", title, unit, v, lim, Verdict.FAIL,
                f"verification: {name} left {_fmt(v, dunit, scale)} after compensation, "
                f"limit {_fmt(lim, dunit, scale)}"))
        else:
            out.append(CheckVerdict(
                f"verification.{name}", title, unit, v, lim, Verdict.PASS,
                f"verification: {name} left {_fmt(v, dunit, scale)}, within "
                f"{_fmt(lim, dunit, scale)}"))
    return out


def consistency_check(result: Any, on_fail: OnFail) -> CheckVerdict | None:
    """The chi-square test of the fit against its noise model (docs/srt-math-extensions.md,
    the Birge ratio of eq. [22]) as a row: value p, failing when the result says the fit
    is inconsistent. An inconsistent fit means the data hold an error the model lacks (a
    wrong fixture heading or site, a loose mounting): the values may be off by more than
    even the widened sigmas say, so `on_fail` (the profile's `limits.inconsistent_fit`)
    fails the run or asks for an engineer's approval. None: the result holds no test."""
    name, title = "fit_consistency", "fit consistent with the noise model (chi-square p)"
    consistent = getattr(result, "consistent", None)
    p = _number(getattr(result, "p_value", None))
    if consistent is None:  # a result without the test (stored before it was): no row
        return None
    chi2, dof = _number(getattr(result, "chi2", None)), getattr(result, "dof", None)
    birge = _number(getattr(result, "birge_ratio", None))
    scale = _number(getattr(result, "sigma_scale", None))
    size = f"chi2 {chi2:.4g} on {dof} dof" if chi2 is not None and dof else "chi-square"
    if chi2 is not None and dof:
        size += f" (chi2/dof {chi2 / dof:.3g}, Birge ratio {birge or (chi2 / dof) ** 0.5:.3g})"
    if p is not None:
        size += f", p = {p:.2g}"
    if consistent:
        return CheckVerdict(name, title, "1", p, None, Verdict.PASS,
                            f"the fit is consistent with the noise model: {size}", on_fail)
    scaled = f"; sigmas widened {scale:.3g}x" if scale is not None and scale != 1.0 else ""
    then = (" (needs an engineer's approval)" if on_fail == OnFail.APPROVAL else "")
    return CheckVerdict(
        name, title, "1", p, None, Verdict.FAIL,
        f"the fit is inconsistent with the noise model: {size}{scaled}: the data hold an "
        "error the model lacks (fixture heading or site wrong, loose mounting?)" + then,
        on_fail)


def _noise_dict(result: Any) -> Mapping[str, Any] | None:
    noise = getattr(result, "noise", None)
    if noise is not None and hasattr(noise, "as_dict"):
        noise = noise.as_dict()
    return noise if isinstance(noise, Mapping) else None


def noise_checks(limits: Mapping[str, float], result: Any) -> list[CheckVerdict]:
    """The unit's noise figures (docs/srt-math-extensions.md eqs. [24]-[26]) against the
    profile's `[limits.noise]`: one row per limit, its value the worst axis. A bias
    instability that is only an upper bound (windows too short to reach the floor) passes
    only when the bound is within the limit."""
    noise = _noise_dict(result)
    out = []
    for key, lim in limits.items():
        figure, title, unit, bound_flag = NOISE_LIMITS[key]
        name = f"noise.{figure}"
        axes = noise.get(figure) if noise is not None else None
        vals = {a: _number(v) for a, v in axes.items()} if isinstance(axes, Mapping) else {}
        vals = {a: v for a, v in vals.items() if v is not None}
        if not vals:
            out.append(CheckVerdict(name, title, unit, None, lim, Verdict.FAIL,
                                    f"{title} was not measured (no stationary data to compute "
                                    f"it), limit {lim:.3g} {unit}"))
            continue
        axis = max(vals, key=lambda a: vals[a])
        v = vals[axis]
        bound = bool(bound_flag and noise is not None and noise.get(bound_flag))
        what = f"{title} {'at most ' if bound else ''}{v:.3g} {unit} (axis {axis})"
        if v > lim:
            hint = (": the windows are too short to measure it below the limit (longer "
                    "stationary windows)") if bound else ""
            out.append(CheckVerdict(name, title, unit, v, lim, Verdict.FAIL,
                                    f"{what} exceeds the limit of {lim:.3g} {unit}{hint}"))
        else:
            out.append(CheckVerdict(name, title, unit, v, lim, Verdict.PASS,
                                    f"{what} within {lim:.3g} {unit}"))
    return out


def judge(profile: Profile, result: Solution, *,
          verification_left: Mapping[str, float] | None = None,
          approved_by: str | None = None) -> VerdictTable:
    """The verdict table of a processed run under `profile`'s limits.

    Rows follow the result's parameters in its order; limits the profile gives for
    parameters the result lacks are ignored. `verification_left`: the errors left after
    the verification pass, judged against the profile's verification limits.
    `approved_by`: the engineer who approves the run's failed `approval` rows (the run
    page's approve action judges the stored result again with it).
    """
    rows = []
    for name, value in result.errors.items():
        lim = profile.limits.get(name)
        rows.append(judge_parameter(name, value, result.sigma.get(name),
                                    None if lim is None else lim.max_abs,
                                    None if lim is None else lim.max_sigma))
    checks = [residual_check(result.residual_rms_mps2, profile.residual_rms_max_mps2)]
    fit = consistency_check(result, OnFail(profile.inconsistent_fit))
    if fit is not None:
        checks.append(fit)
    checks += noise_checks(profile.noise_limits, result)
    if verification_left is not None:
        checks += verification_checks(profile.verification_max_abs, verification_left)
    if approved_by:
        checks = [replace(c, approved_by=approved_by) if c.awaits_approval else c
                  for c in checks]
    return VerdictTable(tuple(rows), tuple(checks))


@dataclass(frozen=True)
class StoredSolution:
    """A stored processing result (`runs.result`, the `process --json` object) as the
    judge reads it: the approve action judges a finished run again from what it stored."""

    errors: Mapping[str, float]
    sigma: Mapping[str, float | None]
    residual_rms_mps2: float
    chi2: float | None = None
    dof: int | None = None
    p_value: float | None = None
    consistent: bool | None = None
    birge_ratio: float | None = None
    sigma_scale: float | None = None
    noise: Mapping[str, Any] | None = None

    @classmethod
    def from_result(cls, d: Mapping[str, Any]) -> StoredSolution:
        """Raises ValueError when the stored result lacks what the judge needs."""
        if not isinstance(d, Mapping) or not isinstance(d.get("errors"), Mapping):
            raise ValueError("the stored result has no errors to judge")
        return cls(errors=d["errors"], sigma=d.get("sigma") or {},
                   residual_rms_mps2=d.get("residual_rms_mps2"),  # type: ignore[arg-type]
                   chi2=d.get("chi2"), dof=d.get("dof"), p_value=d.get("p_value"),
                   consistent=d.get("consistent"), birge_ratio=d.get("birge_ratio"),
                   sigma_scale=d.get("sigma_scale"), noise=d.get("noise"))


def not_judged(errors: Mapping[str, Any] | None,
               sigma: Mapping[str, Any] | None) -> VerdictTable:
    """The table of a coefficient set stored before verdicts were: values and sigmas as
    stored, every row `not_judged` (no second judgement of an old run)."""
    errors, sigma = errors or {}, sigma or {}
    rows = []
    for name in errors:
        group, unit, dunit, scale = _units(name)
        rows.append(ParameterVerdict(name, group, unit, dunit, scale, _number(errors[name]),
                                     _number(sigma.get(name)), None, None, Verdict.NOT_JUDGED,
                                     NOT_JUDGED_REASON))
    return VerdictTable(tuple(rows))
