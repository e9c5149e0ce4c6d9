"""Read queries behind the engineer's pages: units, runs, sequences, events, coefficients.

The one reader of a unit by serial, of a run's sequence attempts and of its coefficient
sets: station.store.runs (a resume's completed sequences, a run's solved verdicts) reads
them here too.

Each takes a read connection and returns plain dicts ready for a template. Queries are
written to use the indexes of migrations/0001 (serial prefix as a range on the unique
index, runs by unit and start time), so pages stay fast with many thousands of runs.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from typing import Any

from station.states import Outcome

OUTCOMES = tuple(str(o) for o in Outcome)
PAGE_SIZE = 100


def _json(text: str | None, default: Any = None) -> Any:
    return json.loads(text) if text else default


@dataclass(frozen=True)
class UnitSearch:
    serial_prefix: str = ""
    model: str = ""
    date_from: str = ""  # YYYY-MM-DD, inclusive
    date_to: str = ""  # YYYY-MM-DD, inclusive
    outcome: str = ""

    def is_empty(self) -> bool:
        return not (self.serial_prefix or self.model or self.date_from or self.date_to
                    or self.outcome)


def search_units(conn: sqlite3.Connection, q: UnitSearch, limit: int = PAGE_SIZE) -> list[dict]:
    """Units with at least one run matching `q` (all units when `q` is empty), newest first.

    Each: id, serial, model, n_runs (matching), last_started, last_run_id, last_outcome
    (of the unit's newest run overall).
    """
    where, params = [], []
    if q.serial_prefix:
        # A range on the unique index instead of LIKE, which would scan (LIKE is
        # case-insensitive in SQLite, so it cannot use a BINARY index).
        where.append("u.serial >= ? AND u.serial < ?")
        params += [q.serial_prefix, q.serial_prefix + "\U0010ffff"]
    if q.model:
        where.append("u.model = ?")
        params.append(q.model)
    if q.date_from:
        where.append("r.started_at >= ?")
        params.append(q.date_from)
    if q.date_to:
        where.append("r.started_at < ?")
        params.append(q.date_to + "T99")  # after every time of that day, as text
    if q.outcome:
        where.append("r.outcome = ?")
        params.append(q.outcome)
    join = "LEFT JOIN" if not (q.date_from or q.date_to or q.outcome) else "JOIN"
    sql = f"""
        SELECT u.id, u.serial, u.model, count(r.id) AS n_runs, max(r.started_at) AS last_started
        FROM units u {join} runs r ON r.unit_id = u.id
        {"WHERE " + " AND ".join(where) if where else ""}
        GROUP BY u.id
        ORDER BY last_started DESC, u.id DESC
        LIMIT ?"""
    rows = [dict(r) for r in conn.execute(sql, [*params, limit])]
    for row in rows:
        last = conn.execute(
            "SELECT id, outcome, status FROM runs WHERE unit_id = ?"
            " ORDER BY started_at DESC, id DESC LIMIT 1",
            (row["id"],),
        ).fetchone()
        row["last_run_id"] = last["id"] if last else None
        row["last_outcome"] = (last["outcome"] or last["status"]) if last else None
    return rows


def models(conn: sqlite3.Connection) -> list[str]:
    return [r[0] for r in conn.execute(
        "SELECT DISTINCT model FROM units WHERE model IS NOT NULL ORDER BY model")]


def unit(conn: sqlite3.Connection, unit_id: int) -> dict | None:
    row = conn.execute("SELECT id, serial, model, created_at FROM units WHERE id = ?",
                       (unit_id,)).fetchone()
    return dict(row) if row else None


def unit_by_serial(conn: sqlite3.Connection, serial: str) -> dict | None:
    row = conn.execute("SELECT id, serial, model, created_at FROM units WHERE serial = ?",
                       (serial,)).fetchone()
    return dict(row) if row else None


_RUN_COLS = """r.id, r.unit_id, u.serial, u.model, r.operator, r.profile_name, r.profile_version,
    r.status, r.outcome, r.reasons, r.aborted_by, r.started_at, r.ended_at, r.duration_s,
    r.software_version, r.config_hash, r.resumed_count, r.sequences_reused"""


def _run_row(row: sqlite3.Row) -> dict:
    d = dict(row)
    d["reasons"] = _json(d.get("reasons"), [])
    d["label"] = d["outcome"] or d["status"]
    return d


def unit_runs(conn: sqlite3.Connection, unit_id: int) -> list[dict]:
    return [_run_row(r) for r in conn.execute(
        f"SELECT {_RUN_COLS} FROM runs r JOIN units u ON u.id = r.unit_id"
        " WHERE r.unit_id = ? ORDER BY r.started_at DESC, r.id DESC", (unit_id,))]


def recent_runs(conn: sqlite3.Connection, limit: int = 10) -> list[dict]:
    return [_run_row(r) for r in conn.execute(
        f"SELECT {_RUN_COLS} FROM runs r JOIN units u ON u.id = r.unit_id"
        " ORDER BY r.started_at DESC, r.id DESC LIMIT ?", (limit,))]


def run(conn: sqlite3.Connection, run_id: int) -> dict | None:
    row = conn.execute(
        f"SELECT {_RUN_COLS}, r.profile, r.site, r.sample_rate_hz, r.limits_version_id,"
        " r.coefficients_in, r.result, r.sim_truth"
        " FROM runs r JOIN units u ON u.id = r.unit_id WHERE r.id = ?", (run_id,)).fetchone()
    if row is None:
        return None
    d = _run_row(row)
    for key in ("profile", "site", "coefficients_in", "result", "sim_truth"):
        d[key] = _json(d[key])
    return d


def sequence_results(conn: sqlite3.Connection, run_id: int,
                     phase: str | None = None) -> list[dict]:
    """A run's sequence attempts (of one `phase` if given) in phase, position, attempt
    order; `spec`, `measurements` and `quality` decoded, {} where there are none."""
    out = []
    for r in conn.execute(
        "SELECT id, run_id, phase, seq_key, seq_id, position, attempt, status, spec, start_t0,"
        " start_t1, end_t0, end_t1, measurements, quality, failure_reason, started_at,"
        " ended_at FROM sequence_results WHERE run_id = ? AND (? IS NULL OR phase = ?)"
        " ORDER BY phase, position, attempt",
        (run_id, phase, phase),
    ):
        d = dict(r)
        for key in ("spec", "measurements", "quality"):
            d[key] = _json(d[key], {})
        out.append(d)
    return out


def events(conn: sqlite3.Connection, run_id: int, limit: int = 2000) -> list[dict]:
    return [dict(r) | {"data": _json(r["data"], {})} for r in conn.execute(
        "SELECT id, ts, sample_index, kind, level, message, data FROM events"
        " WHERE run_id = ? ORDER BY id LIMIT ?", (run_id, limit))]


def coefficient_sets(conn: sqlite3.Connection, run_id: int) -> list[dict]:
    """A run's coefficient sets, oldest first, JSON columns decoded."""
    out = []
    for r in conn.execute(
        'SELECT id, unit_id, run_id, kind, "values", errors, sigma, verdicts, passed,'
        " created_at, approved_by, approved_at FROM coefficient_sets WHERE run_id = ? ORDER BY id",
        (run_id,),
    ):
        d = dict(r)
        for key in ("values", "errors", "sigma", "verdicts"):
            d[key] = _json(d[key])
        out.append(d)
    return out


def limits_version(conn: sqlite3.Connection, version_id: int) -> dict | None:
    row = conn.execute(
        "SELECT id, profile_name, version, body, body_format, sha256, created_by, created_at"
        " FROM limits_versions WHERE id = ?", (version_id,)).fetchone()
    return dict(row) if row else None


def raw_chunk_count(conn: sqlite3.Connection, run_id: int) -> int:
    return int(conn.execute("SELECT count(*) FROM raw_chunks WHERE run_id = ?",
                            (run_id,)).fetchone()[0])
