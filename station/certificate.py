"""The calibration certificate of a run, as a function of its record.

    cert = certificate(record, verdicts, recording=digest)
    isinstance(cert, Certificate)      # a result to certify: PASS or FAIL with its table
    isinstance(cert, NoCertificate)    # running, interrupted, aborted, or no solution: why

`record` is the run's full record (station.mes.records.run_record: what the MES gets and
what a fleet server stores), `verdicts` the verdict table stored with the run's solved
coefficient set (station.verdict; rendered as stored, never judged again), `recording`
the digest of the run's recording as the station serves it (station.store.recordings).
Pure: no I/O. The web page, its print style sheet and the PDF all render this one object
(templates/certificate.html).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from station.srt.earth import Site
from station.states import RunStatus
from station.store.recordings import RecordingDigest
from station.verdict import CheckVerdict, ParameterVerdict, VerdictTable

#: The noise figures of docs/formats.md section 2 (`noise`), in the order shown:
#: (key, what, unit).
NOISE_FIGURES = (
    ("arw_deg_rt_h", "gyro angle random walk", "deg/√h"),
    ("gyro_bias_instability_deg_h", "gyro bias instability", "deg/h"),
    ("vrw_mps_rt_h", "accelerometer velocity random walk", "m/s/√h"),
    ("accel_bias_instability_ug", "accelerometer bias instability", "µg"),
)
#: Figures that may be upper bounds (the windows were too short to reach the floor).
_BOUND_FLAGS = {"gyro_bias_instability_deg_h": "gyro_bias_instability_is_bound",
                "accel_bias_instability_ug": "accel_bias_instability_is_bound"}


@dataclass(frozen=True)
class NoiseRow:
    what: str
    unit: str
    x: float | None
    y: float | None
    z: float | None
    upper_bound: bool = False  # the value is an upper bound, not a measurement


@dataclass(frozen=True)
class SiteFacts:
    latitude_deg: float
    height_m: float
    fixture_heading_deg: float
    gravity_mps2: float
    gravity_surveyed: bool  # False: WGS-84 normal gravity at latitude and height


@dataclass(frozen=True)
class Approval:
    by: str | None
    at: str | None
    #: Failed run-level checks that ask for an engineer's approval (verdict table).
    required_for: tuple[CheckVerdict, ...] = ()

    @property
    def approved(self) -> bool:
        return self.by is not None


@dataclass(frozen=True)
class Certificate:
    run_id: int
    number: str  # the certificate's reference: <station>-<run id>
    serial: str
    model: str | None
    station: str | None
    site: SiteFacts | None
    fixture: Mapping[str, Any] | None  # device_id, firmware_version, map_version
    operator: str
    started_at: str
    ended_at: str | None
    duration_s: float | None
    profile_name: str
    profile_version: int | None
    limits_version: Mapping[str, Any] | None  # id, version, sha256, created_at
    software_version: str
    config_hash: str
    algorithm: tuple[tuple[str, str], ...]  # (what, setting) of the computation as run
    sample_rate_hz: float | None
    recording: RecordingDigest | None
    recording_note: str  # why there is no digest, when there is none
    coefficient_set_id: int
    coefficients_created_at: str
    parameters: tuple[ParameterVerdict, ...]
    checks: tuple[CheckVerdict, ...]
    noise: tuple[NoiseRow, ...]
    outcome: str  # the run's outcome as stored (PASS, FAIL)
    reasons: tuple[str, ...]
    judged: bool  # False: a set stored before verdicts were
    approval: Approval
    #: Where the raw data are once `db prune` removed them from the station ("" before).
    raw_data: str = ""

    @property
    def passed(self) -> bool:
        return self.outcome == "PASS"


@dataclass(frozen=True)
class NoCertificate:
    """A run with nothing to certify, and why."""

    run_id: int
    serial: str
    status: str
    outcome: str | None
    why: str


def _site(d: Any) -> SiteFacts | None:
    try:
        s = Site.from_dict(d)
    except ValueError:
        return None
    return SiteFacts(s.latitude_deg, s.height_m, s.fixture_heading_deg, s.g,
                     s.gravity_mps2 is not None)


def _noise(result: Mapping[str, Any]) -> tuple[NoiseRow, ...]:
    noise = result.get("noise")
    if not isinstance(noise, Mapping):
        return ()
    rows = []
    for key, what, unit in NOISE_FIGURES:
        axes = noise.get(key)
        if not isinstance(axes, Mapping):
            continue
        xyz = [axes.get(a) for a in "xyz"]
        rows.append(NoiseRow(what, unit, *(None if v is None else float(v) for v in xyz),
                             upper_bound=bool(noise.get(_BOUND_FLAGS.get(key, ""), False))))
    return tuple(rows)


def _algorithm(record: Mapping[str, Any]) -> tuple[tuple[str, str], ...]:
    """The computation as it ran: the software and what the result says of its own
    iteration and fit. Its settings are those of the profile version (and its sha256)
    named beside it."""
    result = record.get("result") or {}
    out = [("method", "improved strapdown rotation test, iterated (docs/srt-math.md "
                      "section 8), srt-station " + str(record.get("software_version")))]
    if result.get("gyro_bias_mode"):
        out.append(("gyro bias", str(result["gyro_bias_mode"])))
    if result.get("iterations") is not None:
        done = result.get("converged")
        out.append(("iterations", f"{result['iterations']}" + (
            "" if done is None else " (converged)" if done else " (not converged)")))
    if result.get("chi2") is not None and result.get("dof"):
        text = f"chi2 {float(result['chi2']):.1f} on {result['dof']} dof"
        if result.get("p_value") is not None:
            text += f", p = {float(result['p_value']):.3g}"
        scale = result.get("sigma_scale")
        if scale is not None and float(scale) != 1.0:
            text += f"; sigmas scaled by {float(scale):.3g}"
        out.append(("fit consistency", text))
    return tuple(out)


def _no_certificate(record: Mapping[str, Any], why: str) -> NoCertificate:
    return NoCertificate(int(record["id"]), str(record["serial"]), str(record["status"]),
                         record.get("outcome"), why)


def certificate(record: Mapping[str, Any], verdicts: VerdictTable | None, *,
                recording: RecordingDigest | None = None,
                recording_note: str = "") -> Certificate | NoCertificate:
    """The certificate of the run `record`, or why it has none."""
    run = f"Run {record['id']} of {record['serial']}"
    status = record["status"]
    reasons = [str(r) for r in record.get("reasons") or []]
    if status == RunStatus.RUNNING:
        return _no_certificate(record, f"{run} is still running: its certificate is made "
                                       "when it ends with a result.")
    if status == RunStatus.INTERRUPTED:
        return _no_certificate(record, f"{run} was interrupted before it ended (the station "
                                       "stopped): it has no result to certify. Resume it "
                                       "from the operator panel, or calibrate the unit again.")
    if status == RunStatus.ABORTED:
        by = record.get("aborted_by") or "the station"
        return _no_certificate(record, f"{run} was aborted by {by}"
                               + (f" ({'; '.join(reasons)})" if reasons else "")
                               + ": an aborted run has no result, so there is no "
                                 "certificate. Calibrate the unit again.")
    cset = record.get("coefficient_set")
    if cset is None or verdicts is None:
        return _no_certificate(record, f"{run} ended {record.get('outcome')} before its "
                               "coefficients were solved"
                               + (f" ({'; '.join(reasons)})" if reasons else "")
                               + ": there is no result to certify.")
    station = record.get("station")
    return Certificate(
        run_id=int(record["id"]),
        number=f"{station or 'station'}-{record['id']}",
        serial=str(record["serial"]), model=record.get("model"), station=station,
        site=_site(record.get("site")), fixture=record.get("fixture"),
        operator=str(record["operator"]), started_at=str(record["started_at"]),
        ended_at=record.get("ended_at"), duration_s=record.get("duration_s"),
        profile_name=str((record.get("profile") or {}).get("name")),
        profile_version=(record.get("profile") or {}).get("version"),
        limits_version=record.get("limits_version"),
        software_version=str(record.get("software_version")),
        config_hash=str(record.get("config_hash")),
        algorithm=_algorithm(record), sample_rate_hz=record.get("sample_rate_hz"),
        recording=recording,
        recording_note=recording_note or ("" if recording else "no recording stored"),
        coefficient_set_id=int(cset["id"]), coefficients_created_at=str(cset["created_at"]),
        parameters=verdicts.parameters, checks=verdicts.checks,
        noise=_noise(record.get("result") or {}),
        outcome=str(record.get("outcome")), reasons=tuple(reasons),
        judged=verdicts.judged,
        approval=Approval(cset.get("approved_by"), cset.get("approved_at"),
                          tuple(verdicts.needs_approval)),
        raw_data=str((record.get("raw_data_pruned") or {}).get("description", "")),
    )
