"""Retention: the raw data of old ended runs removed from the station, the rest kept.

    runs = candidates(db, "2026-01-01")            # ended before, raw data still here
    prune_run(db, run, fleet_url=..., fleet_sha256=...)   # one run, one transaction
    where = pruned(db, run_id)                     # None, or where the raw data went

A run's raw data are removed only with its recording's digest kept (recording_digests,
made now if the run has none yet) and, unless forced, a fleet that holds a recording of
that very digest (the caller asks the fleet: station.mes.fleet.held_digest). Every
record, coefficient set, verdict, event and certificate of the run stays; a row of
raw_pruned (migrations/0010) says when, which digest and who holds the copy. The file
gives the space back by VACUUM afterwards (Database.vacuum).
"""

from __future__ import annotations

from dataclasses import dataclass

from station.store.db import Database
from station.store.recordings import ENDED, recording_digest


@dataclass(frozen=True)
class Candidate:
    run_id: int
    serial: str
    ended_at: str
    chunks: int
    sha256: str | None  # the recording's digest, when it could be made


@dataclass(frozen=True)
class Pruned:
    run_id: int
    pruned_at: str
    sha256: str | None
    size_bytes: int | None
    fleet_url: str | None
    fleet_sha256: str | None
    forced: bool

    def describe(self) -> str:
        day = self.pruned_at[:10]
        if self.fleet_url and self.fleet_sha256:
            return (f"raw data pruned on {day}; held by the fleet {self.fleet_url} with "
                    f"digest sha256:{self.fleet_sha256}")
        return (f"raw data pruned on {day} without a copy confirmed by a fleet (forced); "
                f"the recording had digest sha256:{self.sha256}")

    def as_dict(self) -> dict:
        return {"pruned_at": self.pruned_at, "sha256": self.sha256,
                "size_bytes": self.size_bytes, "held_by": "fleet" if self.fleet_url else None,
                "fleet_url": self.fleet_url, "fleet_sha256": self.fleet_sha256,
                "forced": self.forced, "description": self.describe()}


def candidates(db: Database, before: str) -> list[Candidate]:
    """Ended runs (finished, aborted) that ended before `before` (ISO date or time, UTC)
    and still hold raw data, oldest first, with their recording's digest."""
    rows = db.query(
        "SELECT r.id, u.serial, r.ended_at, (SELECT count(*) FROM raw_chunks c "
        "WHERE c.run_id = r.id) AS chunks FROM runs r JOIN units u ON u.id = r.unit_id "
        f"WHERE r.status IN ({', '.join('?' * len(ENDED))}) AND r.ended_at < ? "
        "AND EXISTS (SELECT 1 FROM raw_chunks c WHERE c.run_id = r.id) "
        "ORDER BY r.ended_at, r.id", (*(str(s) for s in ENDED), before))
    out = []
    for r in rows:
        digest = recording_digest(db, int(r["id"]))
        out.append(Candidate(int(r["id"]), r["serial"], r["ended_at"], int(r["chunks"]),
                             digest.sha256 if digest is not None else None))
    return out


def prune_run(db: Database, c: Candidate, *, fleet_url: str | None,
              fleet_sha256: str | None) -> None:
    """Remove the run's raw chunks and record where the data are, in one transaction.
    Without `fleet_url` it is a forced prune (the caller has asked)."""
    held = fleet_url is not None and fleet_sha256 is not None
    if held and fleet_sha256 != c.sha256:
        raise ValueError(f"run {c.run_id}: the fleet holds a recording of digest "
                         f"{fleet_sha256}, not the station's {c.sha256}: not pruned")
    with db.write() as conn:
        size = conn.execute("SELECT size_bytes FROM recording_digests WHERE run_id = ?",
                            (c.run_id,)).fetchone()
        conn.execute("DELETE FROM raw_chunks WHERE run_id = ?", (c.run_id,))
        conn.execute(
            "INSERT INTO raw_pruned (run_id, sha256, size_bytes, fleet_url, fleet_sha256, "
            "forced) VALUES (?, ?, ?, ?, ?, ?)",
            (c.run_id, c.sha256, None if size is None else int(size[0]),
             fleet_url if held else None, fleet_sha256 if held else None, 0 if held else 1))


def pruned(db: Database, run_id: int) -> Pruned | None:
    """Where the run's raw data went, or None while the station holds them."""
    with db.read() as conn:
        return pruned_in(conn, run_id)


def pruned_in(conn, run_id: int) -> Pruned | None:  # conn: sqlite3.Connection
    row = conn.execute("SELECT * FROM raw_pruned WHERE run_id = ?", (run_id,)).fetchone()
    if row is None:
        return None
    return Pruned(int(row["run_id"]), row["pruned_at"], row["sha256"], row["size_bytes"],
                  row["fleet_url"], row["fleet_sha256"], bool(row["forced"]))
