"""Response models of /api/v1: the versioned JSON the MES relies on (fields only added)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from station.states import Outcome, Phase, RunStatus, SequenceStatus
from station.verdict import OnFail, Verdict


class ProfileRef(BaseModel):
    name: str = Field(description="Product profile the run used.")
    version: int | None = Field(description="Version of that profile, if versioned.")


class RunSummary(BaseModel):
    id: int = Field(description="Run id, unique in this server's database (a station's "
                                "or the fleet's).")
    serial: str = Field(description="Serial number of the unit.")
    model: str | None = Field(description="Model of the unit.")
    station: str | None = Field(description="Name of the station that ran it.")
    station_run_id: int | None = Field(
        default=None,
        description="The run's id at the station that ran it (on a station, `id`).")
    operator: str = Field(description="User who started the run.")
    status: RunStatus
    outcome: Outcome | None = Field(description="Set once the run has ended.")
    started_at: str = Field(description="ISO-8601 UTC with milliseconds and Z suffix.")
    ended_at: str | None
    profile: ProfileRef
    software_version: str


class RunPage(BaseModel):
    runs: list[RunSummary]
    next_cursor: str | None = Field(
        description=(
            "Pass as `cursor` to get the next page; null when there is nothing after this "
            "page now. An ascending listing (`since`) always returns a cursor after a "
            "non-empty page, so a client can poll with it for runs that start later."
        )
    )
    limit: int


class Unit(BaseModel):
    serial: str
    model: str | None


class LimitsVersion(BaseModel):
    id: int
    profile_name: str
    version: int
    sha256: str | None
    created_at: str


class FixtureIdentity(BaseModel):
    device_id: int = Field(description="The fixture's DEVICE_ID register.")
    firmware_version: str = Field(description="Its firmware version, major.minor.")
    map_version: int = Field(description="The register map version it reported.")


class FixtureRunSibling(BaseModel):
    run_id: int
    slot: int | None
    serial: str


class FixtureRunLink(BaseModel):
    id: int = Field(description="The fixture run: one motion program for every unit on it.")
    slot: int | None = Field(description="The slot of this run's unit, from 1.")
    slots: int = Field(description="The slots of the fixture.")
    runs: list[FixtureRunSibling] = Field(
        description="The runs of the fixture run by slot, this one included.")


class ParameterLimit(BaseModel):
    max_abs: float | None
    max_sigma: float | None


class Parameter(BaseModel):
    """One estimated error parameter of a run (docs/srt-math.md section 5) and its verdict."""

    name: str = Field(description="Parameter name, e.g. kxx, nxy, lz.")
    group: str = Field(description="Parameter group, e.g. gyro_scale, accel_bias.")
    unit: str = Field(description="SI unit of value, sigma and limit: 1, rad or m/s^2.")
    value: float | None = Field(description="Error measured by the run, SI units.")
    sigma: float | None = Field(description="One-standard-deviation uncertainty of value.")
    limit: float | None = Field(description="Largest allowed |value| under the run's limits.")
    sigma_limit: float | None = Field(description="Largest allowed sigma under the run's limits.")
    verdict: Verdict = Field(
        description=(
            "As the run judged it: `pass`/`fail` against the limits; `not_observable` when "
            "the run's sequences cannot separate it (no sigma: it fails the run); "
            "`no_limit` when the profile sets none; `not_judged` for a set stored before "
            "verdicts were (records before version 2 said `none`)."
        )
    )
    reason: str = Field(description="The verdict as a sentence for people.")


class Check(BaseModel):
    """A run-level check (fit residual RMS, verification pass, ...) and its verdict."""

    name: str = Field(description="e.g. residual_rms, verification.kxx.")
    title: str
    unit: str = Field(description="SI unit of value and limit.")
    value: float | None
    limit: float | None
    verdict: Verdict
    reason: str
    on_fail: OnFail = Field(
        description="`fail`: a failure fails the run; `approval`: an engineer may approve it."
    )
    approved_by: str | None = Field(
        default=None,
        description="Who approved this failed `approval` check (it no longer holds the run).")


class CoefficientSet(BaseModel):
    id: int
    run_id: int | None = Field(description="Run that produced the set (null for nominal).")
    kind: Literal["solved", "verification", "nominal"]
    values: Any = Field(description="Compensation coefficients as the station stores them.")
    parameters: list[Parameter]
    checks: list[Check] = Field(description="Run-level checks judged with the parameters.")
    passed: bool | None = Field(description="Whether the set passed the run's limits.")
    awaiting_approval: bool = Field(
        default=False,
        description="The set fails only on checks an engineer may approve: the run is FAIL "
                    "until approved, then PASS (the MES gets the updated record).")
    created_at: str
    approved_by: str | None
    approved_at: str | None


class SequenceResult(BaseModel):
    phase: Phase
    key: str = Field(description="Sequence key, unique in the run (s0, s1, ...).")
    id: str = Field(description="Table 1 sequence id or a user-defined name.")
    position: int
    attempt: int
    status: SequenceStatus
    start_window_s: list[float] | None = Field(description="[t0, t1] on the IMU clock, s.")
    end_window_s: list[float] | None = Field(description="[t0, t1] on the IMU clock, s.")
    measurements: Any = Field(description="dA_H and down measurements of this attempt.")
    quality: Any = Field(description="Quality figures of this attempt.")
    failure_reason: str | None
    started_at: str
    ended_at: str | None


class FitConsistency(BaseModel):
    """How well the fit matches its noise model, and by how much the sigmas were widened."""

    chi2: float
    dof: int
    chi2_per_dof: float | None
    p_value: float | None
    consistent: bool = Field(description="p at or above the significance level (1e-3).")
    birge_ratio: float | None = Field(description="sqrt(chi2 / dof).")
    sigma_scale: float | None = Field(
        description="By how much the sigmas grew beyond the noise model's (1: not widened).")


class RunRecord(RunSummary):
    record_version: int = Field(description="Version of this record's shape (now 2).")
    unit: Unit
    station_site: Any = Field(description="Site configured for the station, if known.")
    site: Any = Field(description="Site used by the run (latitude, height, heading, gravity).")
    config_hash: str = Field(description="Hash of the station configuration used.")
    limits_version: LimitsVersion | None
    limits: dict[str, ParameterLimit] = Field(
        description="Limits (SI) the run was judged against, by parameter name."
    )
    limits_error: str | None = Field(
        description="Why the run's stored profile gave no limits, if it did not."
    )
    reasons: Any = Field(description="Why the run passed, failed or was aborted.")
    aborted_by: str | None
    fixture: FixtureIdentity | None = Field(
        default=None,
        description="The fixture as it identified itself when the run homed it (the last "
                    "homing, for a resumed run); null for runs recorded before it was stored.")
    fixture_run: FixtureRunLink | None = Field(
        default=None,
        description="The fixture run this run's unit was calibrated in, with its sibling "
                    "units; null for runs recorded before fixture runs were stored.")
    duration_s: float | None = Field(description="Run duration on the station clock, s.")
    sample_rate_hz: float | None
    resumed_count: int
    sequences_reused: int
    coefficients_in: Any = Field(description="Coefficients applied during the run.")
    coefficient_set: CoefficientSet | None = Field(description="The set the run solved.")
    result: Any = Field(description="Processing result (errors, sigma, iterations, residuals).")
    fit: FitConsistency | None = Field(
        default=None,
        description="The chi-square test of the fit against its noise model; null for runs "
                    "without a result or stored before the test.")
    sequences: list[SequenceResult]


class UnitHistory(BaseModel):
    serial: str
    model: str | None
    created_at: str
    runs: list[RunSummary] = Field(description="All runs of the unit, newest first (on a "
                                               "fleet server, from every station).")
    stations: list[str] = Field(default_factory=list,
                                description="The names of the stations that ran the unit.")
    current_coefficient_set: CoefficientSet | None = Field(
        description="The newest solved coefficient set that passed or was approved, if any."
    )
    current_run_id: int | None = Field(
        default=None,
        description="The id (on this server) of the run that solved the current set.")


class CoefficientRow(BaseModel):
    """One entry of the coefficient table (the JSON form of the CSV rows)."""

    name: str = Field(description="`triad.quantity.axes`, e.g. gyro.matrix.xy, accel.bias.z.")
    value: float
    sigma: float | None = Field(description="Uncertainty of the SRT estimate behind the entry.")
    unit: str
    parameter: str | None = Field(description="The SRT parameter estimated for the entry.")
    verdict: Verdict | None = Field(description="That parameter's verdict, as the run judged it.")


class RunCoefficients(BaseModel):
    run_id: int
    serial: str
    coefficient_set: CoefficientSet
    table: list[CoefficientRow] = Field(description="The set as the IMU loads it.")


class ParameterSpread(BaseModel):
    """One parameter across the chosen runs (station/repeatability.py)."""

    name: str
    group: str
    unit: str = Field(description="SI unit of mean, std and mean_sigma.")
    display_unit: str
    display_scale: float = Field(description="value / display_scale is in display_unit.")
    n: int = Field(description="Runs that estimated the parameter (value and sigma).")
    mean: float | None
    std: float | None = Field(description="Standard deviation across the runs (n - 1).")
    mean_sigma: float | None = Field(description="Mean of the sigmas the runs reported.")
    ratio: float | None = Field(description="std / mean_sigma: near 1, the sigma is honest.")
    ratio_tolerance: float | None = Field(
        description="2 / sqrt(2 (n - 1)): two standard deviations of the ratio if honest.")
    honest: bool | None = Field(description="|ratio - 1| within ratio_tolerance.")


class RepeatabilityTable(BaseModel):
    runs: list[int] = Field(description="The runs, in the order given.")
    parameters: list[ParameterSpread]

