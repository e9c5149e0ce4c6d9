"""How clean a run's data were: IMU link breaks, fixture link retries, repeated sequences.

    q = run_data_quality(conn, run_id)
    q.imu_missing, q.imu_crc_errors, q.fixture_retries, q.repeated

Counted from what the runner stored as it went: an `imu` event for every break in the
IMU data (samples missing by the sequence counter, packets with CRC errors, the link
re-opened), a `fixture` event for every request the Modbus link retried or every move
accepted on its final error after the settle time (station.fixture.interface.LinkEvent),
and one `sequence_results` row per attempt at each sequence with the reason a failed
attempt was repeated. Nothing here is judged: these are the counts the run page shows
beside the verdict table.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass

from station.states import SequenceStatus


@dataclass(frozen=True)
class RepeatedSequence:
    """A sequence that needed more than one attempt."""

    phase: str
    key: str
    seq_id: str
    attempts: int
    completed: bool  # its last attempt succeeded
    failures: tuple[str, ...]  # why each failed attempt failed, in order


@dataclass(frozen=True)
class DataQuality:
    imu_missing: int  # samples missing (IMU sequence counter gaps), whole run
    imu_crc_errors: int  # packets dropped for a bad CRC
    imu_reopened: int  # times the IMU link was re-opened
    fixture_retries: int  # Modbus requests sent again after a transient error
    fixture_settle_accepts: int  # moves accepted on their final error, without IN_POSITION
    sequences: int  # distinct (phase, sequence) attempted
    attempts: int  # attempts made in all
    repeated: tuple[RepeatedSequence, ...]

    @property
    def retries(self) -> int:
        """Attempts beyond the first of each sequence."""
        return self.attempts - self.sequences

    @property
    def clean(self) -> bool:
        return not (self.imu_missing or self.imu_crc_errors or self.imu_reopened
                    or self.fixture_retries or self.repeated)


def run_data_quality(conn: sqlite3.Connection, run_id: int) -> DataQuality:
    imu = conn.execute(
        "SELECT coalesce(sum(json_extract(data, '$.missing')), 0) AS missing,"
        " coalesce(sum(json_extract(data, '$.crc_errors')), 0) AS crc,"
        " coalesce(sum(json_extract(data, '$.reconnected') = 1), 0) AS reopened"
        " FROM events WHERE run_id = ? AND kind = 'imu'", (run_id,)).fetchone()
    link = conn.execute(
        "SELECT coalesce(sum(json_extract(data, '$.link_event') = 'retry'), 0) AS retries,"
        " coalesce(sum(json_extract(data, '$.link_event') = 'settle'), 0) AS settles"
        " FROM events WHERE run_id = ? AND kind = 'fixture'", (run_id,)).fetchone()
    by_seq: dict[tuple[str, str], list[sqlite3.Row]] = {}
    for r in conn.execute(
            "SELECT phase, seq_key, seq_id, attempt, status, failure_reason"
            " FROM sequence_results WHERE run_id = ? ORDER BY phase, position, attempt",
            (run_id,)):
        by_seq.setdefault((r["phase"], r["seq_key"]), []).append(r)
    repeated = tuple(
        RepeatedSequence(
            phase=phase, key=key, seq_id=str(rows[0]["seq_id"]), attempts=len(rows),
            completed=rows[-1]["status"] == SequenceStatus.OK,
            failures=tuple(r["failure_reason"] or "no reason recorded" for r in rows
                           if r["status"] == SequenceStatus.FAILED))
        for (phase, key), rows in by_seq.items() if len(rows) > 1)
    return DataQuality(
        imu_missing=int(imu["missing"]), imu_crc_errors=int(imu["crc"]),
        imu_reopened=int(imu["reopened"]), fixture_retries=int(link["retries"]),
        fixture_settle_accepts=int(link["settles"]), sequences=len(by_seq),
        attempts=sum(len(v) for v in by_seq.values()), repeated=repeated)
