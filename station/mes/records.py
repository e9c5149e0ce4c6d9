"""The MES view of stored runs: run summaries, full run records, unit histories.

Plain dicts of JSON values, built from the database by one module so that the REST API
(`GET /api/v1/runs/{id}`) and the outbox push send the very same record. The shape is
versioned by `RECORD_VERSION`: fields are added, and a change of an existing field's
values (version 2, the verdicts) raises the version.

Each estimated parameter is reported with its value (the error the run measured, SI
units), sigma, the limits of the run's profile and the verdict the runner stored with the
coefficient set (station.verdict; never judged again here). Version 2 of the record: the
verdicts are `pass`, `fail`, `not_observable`, `no_limit` and, for sets stored before
verdicts were, `not_judged` (version 1 said `none` and judged the set itself); each
parameter has a `reason` and the set has its run-level `checks`.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from dataclasses import dataclass, replace
from typing import Any

from station.config import ConfigError, profile_from_dict
from station.store.listing import Direction, RunFilter, page_sql
from station.store.prune import pruned_in
from station.store.runs import verdict_table
from station.store.timestamps import utc_text
from station.verdict import CheckVerdict, ParameterVerdict, Verdict, VerdictTable

RECORD_VERSION = 2

_SUMMARY_COLUMNS = """
    r.id, r.status, r.outcome, r.started_at, r.ended_at, r.operator, r.profile_name,
    r.profile_version, r.software_version, u.serial, u.model, s.name AS station_name
"""
_FROM = """
    FROM runs r JOIN units u ON u.id = r.unit_id LEFT JOIN stations s ON s.id = r.station_id
"""


def _json(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def summary_from_row(row: sqlite3.Row) -> dict[str, Any]:
    return {
        "id": int(row["id"]),
        "serial": row["serial"],
        "model": row["model"],
        "station": row["station_name"],
        "operator": row["operator"],
        "status": row["status"],
        "outcome": row["outcome"],
        "started_at": row["started_at"],
        "ended_at": row["ended_at"],
        "profile": {"name": row["profile_name"], "version": row["profile_version"]},
        "software_version": row["software_version"],
    }


def list_runs(
    conn: sqlite3.Connection,
    flt: RunFilter,
    *,
    direction: Direction,
    after: tuple[str, int] | None,
    limit: int,
) -> list[sqlite3.Row]:
    """Up to `limit` runs in keyset order strictly after `after` = (started_at text, id):
    `desc` newest first, `asc` oldest first (station.store.listing)."""
    page, params = page_sql(flt, direction=direction, after=after, limit=limit,
                            placeholder="?", time=utc_text)
    return conn.execute(f"SELECT {_SUMMARY_COLUMNS} {_FROM} {page}", params).fetchall()


@dataclass(frozen=True)
class RunLimits:
    """Per-parameter limits of a run (SI): {name: (max_abs, max_sigma)}; `error` when the
    stored profile could not be read, so that a record says so instead of judging nothing."""

    by_name: dict[str, tuple[float | None, float | None]]
    error: str | None = None


def limits_of_profile(profile: Any) -> RunLimits:
    """The limits of a stored profile body (`Profile.as_dict()`), parsed as the runner does."""
    if not isinstance(profile, dict) or not profile:
        return RunLimits({}, "the run has no stored profile")
    try:
        parsed = profile_from_dict(profile, "stored profile")
    except ConfigError as e:
        return RunLimits({}, str(e))
    return RunLimits({n: (lim.max_abs, lim.max_sigma) for n, lim in parsed.limits.items()})


def coefficient_entries(table: VerdictTable) -> list[dict[str, Any]]:
    """The parameters of a stored verdict table, in its order, SI units."""
    return [_parameter(p) for p in table.parameters]


def _parameter(p: ParameterVerdict) -> dict[str, Any]:
    return {
        "name": p.name,
        "group": p.group,
        "unit": p.unit,
        "value": p.value,
        "sigma": p.sigma,
        "limit": p.max_abs,
        "sigma_limit": p.max_sigma,
        "verdict": str(p.verdict),
        "reason": p.reason,
    }


def _check(c: CheckVerdict) -> dict[str, Any]:
    return {"name": c.name, "title": c.title, "unit": c.unit, "value": c.value,
            "limit": c.limit, "verdict": str(c.verdict), "reason": c.reason,
            "on_fail": str(c.on_fail), "approved_by": c.approved_by}


def coefficient_set_from_row(row: sqlite3.Row) -> dict[str, Any]:
    table = verdict_table({k: row[k] if k == "verdicts" else _json(row[k])
                           for k in ("errors", "sigma", "verdicts")})
    return {
        "id": int(row["id"]),
        "run_id": row["run_id"],
        "kind": row["kind"],
        "values": _json(row["values"]),
        "parameters": coefficient_entries(table),
        "checks": [_check(c) for c in table.checks],
        "passed": None if row["passed"] is None else bool(row["passed"]),
        "awaiting_approval": table.awaiting_approval,
        "created_at": row["created_at"],
        "approved_by": row["approved_by"],
        "approved_at": row["approved_at"],
    }


_SET_COLUMNS = (
    'id, run_id, kind, "values", errors, sigma, verdicts, passed, created_at, approved_by, '
    "approved_at"
)


def run_coefficient_set(conn: sqlite3.Connection, run_id: int) -> dict | None:
    """The coefficient set a run solved (its latest 'solved' set), or None."""
    row = conn.execute(
        f"SELECT {_SET_COLUMNS} FROM coefficient_sets WHERE run_id = ? AND kind = 'solved' "
        "ORDER BY id DESC LIMIT 1",
        (run_id,),
    ).fetchone()
    return coefficient_set_from_row(row) if row else None


def _run_limits(run_row: sqlite3.Row, coefficient_set: dict[str, Any] | None) -> RunLimits:
    """Limits as the run was judged against them: those of its stored verdict table
    (`coefficient_set["parameters"]`) for every parameter the table judged. The stored
    profile names the parameters and gives the limits the table does not hold: for a run
    not judged (running, aborted, a set stored before verdicts were) and for parameters
    the run did not estimate (the g-sensitivity when it was off)."""
    limits = limits_of_profile(_json(run_row["profile"]))
    judged = {p["name"]: (p["limit"], p["sigma_limit"])
              for p in (coefficient_set or {}).get("parameters", ())
              if p["verdict"] != str(Verdict.NOT_JUDGED)}
    if not judged:
        return limits
    return replace(limits, by_name={n: judged.get(n, lim) for n, lim in limits.by_name.items()})


def run_record(conn: sqlite3.Connection, run_id: int) -> dict[str, Any] | None:
    """The full record of run `run_id`, or None if there is no such run.

    Works on a reader connection (one snapshot for all its reads) and inside a write
    transaction (e.g. the one finishing the run, to build its outbox payload).
    """
    if conn.in_transaction:
        return _run_record(conn, run_id)
    conn.execute("BEGIN")
    try:
        return _run_record(conn, run_id)
    finally:
        conn.execute("COMMIT")


def _run_record(conn: sqlite3.Connection, run_id: int) -> dict[str, Any] | None:
    row = conn.execute(
        f"SELECT r.*, {_SUMMARY_COLUMNS}, s.site AS station_site {_FROM} WHERE r.id = ?",
        (run_id,),
    ).fetchone()
    if row is None:
        return None
    coefficient_set = run_coefficient_set(conn, run_id)
    limits = _run_limits(row, coefficient_set)
    lv = None
    if row["limits_version_id"] is not None:
        lvr = conn.execute(
            "SELECT id, profile_name, version, sha256, created_at FROM limits_versions "
            "WHERE id = ?",
            (row["limits_version_id"],),
        ).fetchone()
        if lvr is not None:
            lv = {
                "id": int(lvr["id"]),
                "profile_name": lvr["profile_name"],
                "version": int(lvr["version"]),
                "sha256": lvr["sha256"],
                "created_at": lvr["created_at"],
            }
    seqs = conn.execute(
        "SELECT phase, seq_key, seq_id, position, attempt, status, start_t0, start_t1, "
        "end_t0, end_t1, measurements, quality, failure_reason, started_at, ended_at "
        "FROM sequence_results WHERE run_id = ? ORDER BY phase, position, attempt",
        (run_id,),
    ).fetchall()
    record = summary_from_row(row)
    result = _json(row["result"])
    record.update(
        {
            "record_version": RECORD_VERSION,
            "unit": {"serial": row["serial"], "model": row["model"]},
            "station_site": _json(row["station_site"]),
            "site": _json(row["site"]),
            "config_hash": row["config_hash"],
            "limits_version": lv,
            "limits": {
                name: {"max_abs": a, "max_sigma": sg} for name, (a, sg) in limits.by_name.items()
            },
            "limits_error": limits.error,
            "reasons": _json(row["reasons"]),
            "aborted_by": row["aborted_by"],
            "fixture": run_fixture(conn, run_id),
            "fixture_run": run_fixture_run(conn, run_id),
            "duration_s": row["duration_s"],
            "sample_rate_hz": row["sample_rate_hz"],
            "resumed_count": int(row["resumed_count"]),
            "sequences_reused": int(row["sequences_reused"]),
            "coefficients_in": _json(row["coefficients_in"]),
            "coefficient_set": coefficient_set,
            "result": result,
            "fit": fit_consistency(result),
            "sequences": [_sequence(s) for s in seqs],
        }
    )
    gone = pruned_in(conn, run_id)
    if gone is not None:  # only once `db prune` removed its raw data: where they are
        record["raw_data_pruned"] = gone.as_dict()
    return record


def run_fixture_run(conn: sqlite3.Connection, run_id: int) -> dict[str, Any] | None:
    """The fixture run that carried the run's unit (migration 0007): its id, the unit's
    slot, the fixture's slots and every run of it by slot; None for older runs."""
    row = conn.execute(
        "SELECT f.id, f.slots, r.slot FROM runs r JOIN fixture_runs f "
        "ON f.id = r.fixture_run_id WHERE r.id = ?", (run_id,)).fetchone()
    if row is None:
        return None
    runs = conn.execute(
        "SELECT r.id, r.slot, u.serial FROM runs r JOIN units u ON u.id = r.unit_id "
        "WHERE r.fixture_run_id = ? ORDER BY r.slot, r.id", (row["id"],)).fetchall()
    return {"id": int(row["id"]), "slot": row["slot"], "slots": int(row["slots"]),
            "runs": [{"run_id": int(r["id"]), "slot": r["slot"], "serial": r["serial"]}
                     for r in runs]}


def fit_consistency(result: Any) -> dict[str, Any] | None:
    """How well the fit matches its noise model, from a stored result (None: no result or
    one stored before the test): chi2, dof, chi2/dof, p, consistent, the Birge ratio and
    by how much the sigmas were widened (docs/srt-math-extensions.md eq. [22])."""
    if not isinstance(result, dict) or result.get("consistent") is None:
        return None
    chi2, dof = result.get("chi2"), result.get("dof")
    return {"chi2": chi2, "dof": dof,
            "chi2_per_dof": chi2 / dof if isinstance(chi2, int | float) and dof else None,
            "p_value": result.get("p_value"), "consistent": bool(result["consistent"]),
            "birge_ratio": result.get("birge_ratio"),
            "sigma_scale": result.get("sigma_scale", 1.0)}


def run_fixture(conn: sqlite3.Connection, run_id: int) -> dict[str, Any] | None:
    """The fixture as it identified itself at the run's last homing (the runner's
    `fixture` event carrying its DEVICE_ID), or None for runs recorded before that."""
    row = conn.execute(
        "SELECT data FROM events WHERE run_id = ? AND kind = 'fixture' "
        "AND json_extract(data, '$.device_id') IS NOT NULL ORDER BY id DESC LIMIT 1",
        (run_id,)).fetchone()
    if row is None:
        return None
    d = json.loads(row["data"])
    return {"device_id": int(d["device_id"]), "firmware_version": str(d["firmware_version"]),
            "map_version": int(d.get("map_version", 1))}


def _window(t0: float | None, t1: float | None) -> list[float] | None:
    return None if t0 is None or t1 is None else [float(t0), float(t1)]


def _sequence(s: sqlite3.Row) -> dict[str, Any]:
    return {
        "phase": s["phase"],
        "key": s["seq_key"],
        "id": s["seq_id"],
        "position": int(s["position"]),
        "attempt": int(s["attempt"]),
        "status": s["status"],
        "start_window_s": _window(s["start_t0"], s["start_t1"]),
        "end_window_s": _window(s["end_t0"], s["end_t1"]),
        "measurements": _json(s["measurements"]),
        "quality": _json(s["quality"]),
        "failure_reason": s["failure_reason"],
        "started_at": s["started_at"],
        "ended_at": s["ended_at"],
    }


def record_etag(record: dict[str, Any]) -> str:
    """A strong ETag of a record: the sha256 of its canonical JSON."""
    canon = json.dumps(record, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return '"' + hashlib.sha256(canon.encode("utf-8")).hexdigest()[:32] + '"'


def unit_history(conn: sqlite3.Connection, serial: str) -> dict[str, Any] | None:
    """A unit, all its runs (newest first) and its current approved coefficient set."""
    unit = conn.execute(
        "SELECT id, serial, model, created_at FROM units WHERE serial = ?", (serial,)
    ).fetchone()
    if unit is None:
        return None
    runs = conn.execute(
        f"SELECT {_SUMMARY_COLUMNS} {_FROM} WHERE r.unit_id = ? "
        "ORDER BY r.started_at DESC, r.id DESC",
        (unit["id"],),
    ).fetchall()
    # The station's own rule (station.store.runs.current_coefficients): the newest solved
    # set that passed its limits or that an engineer approved.
    approved = conn.execute(
        f"SELECT {_SET_COLUMNS} FROM coefficient_sets WHERE unit_id = ? AND kind = 'solved' "
        "AND (passed = 1 OR approved_by IS NOT NULL) ORDER BY created_at DESC, id DESC LIMIT 1",
        (unit["id"],),
    ).fetchone()
    current = None if approved is None else coefficient_set_from_row(approved)
    return {
        "serial": unit["serial"],
        "model": unit["model"],
        "created_at": unit["created_at"],
        "runs": [summary_from_row(r) for r in runs],
        "current_coefficient_set": current,
    }
