"""Queries for stations, units, runs, sequence results, coefficient sets and limits versions.

Write functions take the writer connection from `db.write()` (so a caller can group
several in one transaction, e.g. finishing a run together with its outbox row); read
functions take a `Database`. JSON columns are decoded into Python objects on read.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from typing import Any

from station.srt.earth import Site
from station.states import Outcome, RunStatus, SequenceStatus
from station.store import queries
from station.store.db import Database
from station.store.listing import RunFilter, page_sql
from station.store.timestamps import utc_text, utcnow
from station.verdict import VerdictTable, not_judged


def _j(value: Any) -> str:
    return json.dumps(value, allow_nan=False)


def _load(text: str | None) -> Any:
    return None if text is None else json.loads(text)


# -- stations, units, limits ----------------------------------------------------------


def ensure_station(conn: sqlite3.Connection, name: str, site: dict[str, Any]) -> int:
    row = conn.execute("SELECT id FROM stations WHERE name = ?", (name,)).fetchone()
    if row:
        conn.execute("UPDATE stations SET site = ? WHERE id = ?", (_j(site), row[0]))
        return int(row[0])
    return int(conn.execute(
        "INSERT INTO stations (name, site) VALUES (?, ?)", (name, _j(site))
    ).lastrowid)


def ensure_unit(conn: sqlite3.Connection, serial: str, model: str | None = None) -> int:
    row = conn.execute("SELECT id, model FROM units WHERE serial = ?", (serial,)).fetchone()
    if row:
        if model and not row["model"]:
            conn.execute("UPDATE units SET model = ? WHERE id = ?", (model, row["id"]))
        return int(row["id"])
    return int(conn.execute(
        "INSERT INTO units (serial, model) VALUES (?, ?)", (serial, model)
    ).lastrowid)


def ensure_limits_version(
    conn: sqlite3.Connection, profile_name: str, version: int, body: dict[str, Any],
    sha256: str, created_by: str | None = None,
) -> int:
    """The limits_versions row of this profile version; a changed body under an existing
    version number is refused (bump `profile.version` when limits change)."""
    row = conn.execute(
        "SELECT id, sha256 FROM limits_versions WHERE profile_name = ? AND version = ?",
        (profile_name, version),
    ).fetchone()
    if row:
        if row["sha256"] != sha256:
            raise ValueError(
                f"profile {profile_name!r} version {version} differs from the one already "
                "used for runs: increase [profile] version when changing a profile"
            )
        return int(row["id"])
    return int(conn.execute(
        "INSERT INTO limits_versions (profile_name, version, body, sha256, created_by) "
        "VALUES (?, ?, ?, ?, ?)",
        (profile_name, version, _j(body), sha256, created_by),
    ).lastrowid)


def unit_id(conn: sqlite3.Connection, serial: str) -> int:
    """The id of unit `serial` (on the caller's connection, e.g. inside a write)."""
    row = conn.execute("SELECT id FROM units WHERE serial = ?", (serial,)).fetchone()
    if row is None:
        raise ValueError(f"there is no unit {serial!r}")
    return int(row[0])


# -- runs -----------------------------------------------------------------------------


@dataclass(frozen=True)
class NewRun:
    serial: str
    model: str | None
    station_name: str
    site: Site
    operator: str
    profile_name: str
    profile_version: int
    profile: dict[str, Any]
    profile_sha256: str
    sample_rate_hz: float
    software_version: str
    config_hash: str
    coefficients_in: dict[str, Any] | None = None
    sim_truth: dict[str, Any] | None = None
    fixture_run_id: int | None = None  # the fixture run carrying it (migration 0007)
    slot: int | None = None  # its slot on the fixture, from 1


def create_fixture_run(conn: sqlite3.Connection, station_name: str, site: Site,
                       slots: int) -> int:
    """One motion program carrying the units of `slots` slots (docs/architecture.md)."""
    station_id = ensure_station(conn, station_name, site.as_dict())
    return int(conn.execute(
        "INSERT INTO fixture_runs (station_id, slots, started_at) VALUES (?, ?, ?)",
        (station_id, int(slots), utcnow())).lastrowid)


def fixture_run_siblings(db: Database, run_id: int) -> list[dict[str, Any]]:
    """The runs of the fixture run that `run_id` belongs to, by slot (itself included);
    [] for a run without a fixture run."""
    return [_run_dict(r) for r in db.query(
        _RUN_SELECT + "WHERE r.fixture_run_id = (SELECT fixture_run_id FROM runs "
        "WHERE id = ?) ORDER BY r.slot, r.id", (run_id,))]


def create_run(conn: sqlite3.Connection, r: NewRun) -> int:
    unit_id = ensure_unit(conn, r.serial, r.model)
    station_id = ensure_station(conn, r.station_name, r.site.as_dict())
    limits_id = ensure_limits_version(
        conn, r.profile_name, r.profile_version, r.profile, r.profile_sha256, r.operator
    )
    return int(conn.execute(
        "INSERT INTO runs (unit_id, station_id, operator, profile_name, profile_version, "
        "profile, site, sample_rate_hz, status, started_at, software_version, config_hash, "
        "limits_version_id, coefficients_in, sim_truth, fixture_run_id, slot) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, 'running', ?, ?, ?, ?, ?, ?, ?, ?)",
        (unit_id, station_id, r.operator, r.profile_name, r.profile_version, _j(r.profile),
         _j(r.site.as_dict()), r.sample_rate_hz, utcnow(), r.software_version, r.config_hash,
         limits_id,
         None if r.coefficients_in is None else _j(r.coefficients_in),
         None if r.sim_truth is None else _j(r.sim_truth), r.fixture_run_id, r.slot),
    ).lastrowid)


def set_run_status(conn: sqlite3.Connection, run_id: int, status: RunStatus) -> None:
    if status not in (RunStatus.RUNNING, RunStatus.INTERRUPTED):
        raise ValueError(f"use finish_run for status {status!r}")
    conn.execute("UPDATE runs SET status = ? WHERE id = ?", (str(status), run_id))


def mark_resumed(conn: sqlite3.Connection, run_id: int, sequences_reused: int) -> None:
    conn.execute(
        "UPDATE runs SET status = 'running', resumed_count = resumed_count + 1, "
        "sequences_reused = ? WHERE id = ?",
        (sequences_reused, run_id),
    )


def finish_run(
    conn: sqlite3.Connection, run_id: int, *, outcome: Outcome, reasons: list[str],
    duration_s: float | None, result: dict[str, Any] | None = None,
    aborted_by: str | None = None,
) -> None:
    if outcome not in tuple(Outcome):
        raise ValueError(f"outcome must be one of {[str(o) for o in Outcome]}, got {outcome!r}")
    status = RunStatus.ABORTED if outcome == Outcome.ABORTED else RunStatus.FINISHED
    conn.execute(
        "UPDATE runs SET status = ?, outcome = ?, reasons = ?, ended_at = ?, duration_s = ?, "
        "result = COALESCE(?, result), aborted_by = ? WHERE id = ?",
        (str(status), str(outcome), _j(reasons), utcnow(), duration_s,
         None if result is None else _j(result), aborted_by, run_id),
    )


def update_duration(conn: sqlite3.Connection, run_id: int, duration_s: float) -> None:
    conn.execute("UPDATE runs SET duration_s = ? WHERE id = ?", (duration_s, run_id))


def mark_running_as_interrupted(conn: sqlite3.Connection) -> list[int]:
    """At start-up: every run still 'running' was cut short by a crash or power loss."""
    ids = [int(r[0]) for r in conn.execute("SELECT id FROM runs WHERE status = 'running'")]
    conn.execute("UPDATE runs SET status = 'interrupted' WHERE status = 'running'")
    return ids


def _run_dict(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    for k in ("profile", "site", "reasons", "coefficients_in", "result", "sim_truth"):
        if k in d:
            d[k] = _load(d[k])
    return d


_RUN_SELECT = (
    "SELECT r.*, u.serial AS serial, u.model AS model, s.name AS station "
    "FROM runs r JOIN units u ON u.id = r.unit_id "
    "LEFT JOIN stations s ON s.id = r.station_id "
)


def run_exists(conn: sqlite3.Connection, run_id: int) -> bool:
    return conn.execute("SELECT 1 FROM runs WHERE id = ?", (run_id,)).fetchone() is not None


def get_run(db: Database, run_id: int) -> dict[str, Any] | None:
    row = db.query_one(_RUN_SELECT + "WHERE r.id = ?", (run_id,))
    return None if row is None else _run_dict(row)


def list_runs(
    db: Database, flt: RunFilter | None = None, *, limit: int = 50,
    before: tuple[str, int] | None = None,
) -> list[dict[str, Any]]:
    """Runs newest first; `before=(started_at, id)` continues after that run (keyset,
    station.store.listing)."""
    page, params = page_sql(flt or RunFilter(), direction="desc", after=before, limit=limit,
                            placeholder="?", time=utc_text)
    return [_run_dict(r) for r in db.query(_RUN_SELECT + page, tuple(params))]


def interrupted_runs(db: Database) -> list[dict[str, Any]]:
    return list_runs(db, RunFilter(status=RunStatus.INTERRUPTED), limit=1000)


# -- sequence results -----------------------------------------------------------------


def start_sequence(
    conn: sqlite3.Connection, run_id: int, *, phase: str, seq_key: str, seq_id: str,
    position: int, attempt: int, spec: dict[str, Any],
) -> int:
    return int(conn.execute(
        "INSERT INTO sequence_results (run_id, phase, seq_key, seq_id, position, attempt, "
        "status, spec, started_at) VALUES (?, ?, ?, ?, ?, ?, 'running', ?, ?)",
        (run_id, phase, seq_key, seq_id, position, attempt, _j(spec), utcnow()),
    ).lastrowid)


def end_sequence(
    conn: sqlite3.Connection, result_id: int, *, status: str,
    windows: tuple[float, float, float, float] | None = None,
    measurements: dict[str, Any] | None = None, quality: dict[str, Any] | None = None,
    failure_reason: str | None = None,
) -> None:
    if status not in (SequenceStatus.OK, SequenceStatus.FAILED):
        raise ValueError(f"sequence status must be 'ok' or 'failed', got {status!r}")
    w = windows or (None, None, None, None)
    conn.execute(
        "UPDATE sequence_results SET status = ?, start_t0 = ?, start_t1 = ?, end_t0 = ?, "
        "end_t1 = ?, measurements = ?, quality = ?, failure_reason = ?, ended_at = ? "
        "WHERE id = ?",
        (status, *w, None if measurements is None else _j(measurements),
         None if quality is None else _j(quality), failure_reason, utcnow(), result_id),
    )


def completed_sequences(db: Database, run_id: int, phase: str = "calibration") -> dict[str, dict]:
    """{seq_key: the ok attempt} of a run: what a resume reuses."""
    with db.read() as conn:
        attempts = queries.sequence_results(conn, run_id, phase)
    out: dict[str, dict] = {}
    for r in attempts:
        if r["status"] == SequenceStatus.OK:
            out[r["seq_key"]] = r
    return out


def abandon_running_sequences(conn: sqlite3.Connection, run_id: int, reason: str) -> None:
    conn.execute(
        "UPDATE sequence_results SET status = 'failed', failure_reason = ?, ended_at = ? "
        "WHERE run_id = ? AND status = 'running'",
        (reason, utcnow(), run_id),
    )


def attempts_so_far(db: Database, run_id: int, phase: str, seq_key: str) -> int:
    row = db.query_one(
        "SELECT COALESCE(MAX(attempt), 0) FROM sequence_results "
        "WHERE run_id = ? AND phase = ? AND seq_key = ?",
        (run_id, phase, seq_key),
    )
    return int(row[0]) if row else 0


# -- coefficient sets -----------------------------------------------------------------


def add_coefficient_set(
    conn: sqlite3.Connection, *, unit_id: int, run_id: int | None, kind: str,
    values: dict[str, Any], errors: dict[str, float | None] | None,
    sigma: dict[str, float | None] | None, verdicts: VerdictTable | None = None,
    passed: bool | None = None,
) -> int:
    """A coefficient set. A solved set carries its verdict table, and `passed` is the
    table's; `passed` alone is for sets that no judge looks at (verification, nominal)."""
    if verdicts is not None:
        if passed is not None and passed != verdicts.passed:
            raise ValueError("passed contradicts the verdict table: give only the table")
        passed = verdicts.passed
    return int(conn.execute(
        'INSERT INTO coefficient_sets (unit_id, run_id, kind, "values", errors, sigma, passed, '
        "verdicts) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        (unit_id, run_id, kind, _j(values), None if errors is None else _j(errors),
         None if sigma is None else _j(sigma), None if passed is None else int(passed),
         None if verdicts is None else _j(verdicts.as_dict())),
    ).lastrowid)


def add_noise_figures(conn: sqlite3.Connection, run_id: int, unit_id: int,
                      noise: dict[str, Any] | None) -> None:
    """The run's noise figures (its result's `noise`, migration 0008) for the trends: the
    figures without the Allan curves, which stay in the result. Nothing without noise."""
    if not noise:
        return
    figures = {k: v for k, v in noise.items() if k != "allan"}
    conn.execute("INSERT OR REPLACE INTO noise_figures (run_id, unit_id, figures) "
                 "VALUES (?, ?, ?)", (run_id, unit_id, _j(figures)))


def verdict_table(coefficient_set: dict[str, Any]) -> VerdictTable:
    """The stored verdict table of a coefficient set (decoded dict of a row); for a set
    stored before verdicts were, a `not_judged` table of its values."""
    stored = coefficient_set.get("verdicts")
    if isinstance(stored, str):
        stored = json.loads(stored)
    if stored is None:
        return not_judged(coefficient_set.get("errors"), coefficient_set.get("sigma"))
    return VerdictTable.from_dict(stored)


def coefficient_set_approval(conn: sqlite3.Connection, set_id: int,
                             run_id: int) -> tuple[bool, str | None]:
    """(whether run `run_id` has coefficient set `set_id`, who approved it if anyone)."""
    row = conn.execute("SELECT approved_by FROM coefficient_sets WHERE id = ? AND run_id = ?",
                       (set_id, run_id)).fetchone()
    return (False, None) if row is None else (True, row["approved_by"])


def approve_coefficient_set(conn: sqlite3.Connection, set_id: int, by: str,
                            verdicts: VerdictTable | None = None) -> None:
    """Record an engineer's approval (it makes the set the unit's current one), with the
    verdict table judged again with the approver (station.runner.approval) when given;
    without one the set's verdicts stay as judged."""
    if verdicts is None:
        conn.execute(
            "UPDATE coefficient_sets SET approved_by = ?, approved_at = ? WHERE id = ?",
            (by, utcnow(), set_id))
        return
    conn.execute(
        "UPDATE coefficient_sets SET approved_by = ?, approved_at = ?, verdicts = ?, "
        "passed = ? WHERE id = ?",
        (by, utcnow(), _j(verdicts.as_dict()),
         None if verdicts.passed is None else int(verdicts.passed), set_id))


def set_outcome(conn: sqlite3.Connection, run_id: int, outcome: Outcome,
                reasons: list[str]) -> None:
    """A finished run's outcome decided again (an engineer's approval passes it)."""
    conn.execute("UPDATE runs SET outcome = ?, reasons = ? WHERE id = ? AND status = ?",
                 (str(outcome), _j(reasons), run_id, str(RunStatus.FINISHED)))


def _coef_dict(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    for k in ("values", "errors", "sigma", "verdicts"):
        d[k] = _load(d[k])
    return d


def solved_verdicts(db: Database, run_id: int) -> VerdictTable | None:
    """The stored verdict table of the run's latest solved set; None: nothing solved."""
    with db.read() as conn:
        sets = queries.coefficient_sets(conn, run_id)
    solved = [c for c in sets if c["kind"] == "solved"]
    return verdict_table(solved[-1]) if solved else None


def current_coefficients(db: Database, serial: str) -> dict[str, Any] | None:
    """The newest passed (or approved) solved set of a unit; None: the unit is new."""
    row = db.query_one(
        "SELECT cs.* FROM coefficient_sets cs JOIN units u ON u.id = cs.unit_id "
        "WHERE u.serial = ? AND cs.kind = 'solved' "
        "AND (cs.passed = 1 OR cs.approved_by IS NOT NULL) "
        "ORDER BY cs.created_at DESC, cs.id DESC LIMIT 1",
        (serial,),
    )
    return None if row is None else _coef_dict(row)


class RunSelectionError(ValueError):
    """A selection of a unit's runs that cannot be used; the message says why."""


class RunNotOfUnit(RunSelectionError):
    """A selected run does not exist or is a run of another unit."""


def unit_solved_tables(conn: sqlite3.Connection, serial: str,
                       run_ids: list[int]) -> list[tuple[int, VerdictTable]] | None:
    """The stored verdict tables of the solved sets of `run_ids`, each a run of unit
    `serial`, in the order given; None: no such unit. Raises RunSelectionError naming a
    run that is repeated, of another unit, or without a solved set."""
    unit = conn.execute("SELECT id FROM units WHERE serial = ?", (serial,)).fetchone()
    if unit is None:
        return None
    if len(set(run_ids)) != len(run_ids):
        raise RunSelectionError("a run is selected twice: select each run once")
    out = []
    for rid in run_ids:
        row = conn.execute(
            "SELECT r.unit_id, cs.errors, cs.sigma, cs.verdicts FROM runs r LEFT JOIN "
            "coefficient_sets cs ON cs.id = (SELECT max(id) FROM coefficient_sets "
            "WHERE run_id = r.id AND kind = 'solved') WHERE r.id = ?", (rid,)).fetchone()
        if row is None or row["unit_id"] != unit["id"]:
            raise RunNotOfUnit(f"run {rid} is not a run of unit {serial}")
        if row["errors"] is None and row["verdicts"] is None:
            raise RunSelectionError(f"run {rid} has no solved coefficients (it ended before "
                                    "a solution): leave it out")
        out.append((rid, set_verdicts(row)))
    return out


def set_verdicts(row: sqlite3.Row) -> VerdictTable:
    """The verdict table of a coefficient set row read with its `errors`, `sigma` and
    `verdicts` columns (see verdict_table)."""
    return verdict_table({"errors": _load(row["errors"]), "sigma": _load(row["sigma"]),
                          "verdicts": row["verdicts"]})

