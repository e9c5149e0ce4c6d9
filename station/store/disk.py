"""The disk the database lives on: its free space, named for the operator, and the check
before a run that the run's raw data will fit.

    describe(path)                     # "the disk at /var/lib/srt (mounted at /): 3.1 GB free"
    free_bytes(path)                   # bytes a non-root writer may still use
    check_room(path, need_bytes)       # raises DiskTooSmall naming the folder and the figures
    usage(db)                          # free space and the days left at the current rate

A run's expected size is `expected_run_bytes(duration_s, rate_hz, slots)`: its samples
times `BYTES_PER_SAMPLE`, the stored size of a raw sample in the format of
station.store.raw (docs/formats.md section 12: 23.8 bytes per KVH sample measured by
`make bench`, rounded up for chunks of other IMUs and the rows beside them), times
`MARGIN` for what a run stores besides (repeated sequences, events, the WAL before its
checkpoint).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # db.py's writer names the disk in its messages: no import at run time
    from station.store.db import Database

#: Stored bytes per raw IMU sample (zstd-packets chunks, docs/formats.md section 12).
BYTES_PER_SAMPLE = 32
#: Room asked for beyond the run's expected raw data: repeated sequences, the WAL.
MARGIN = 2.0
#: And at least this much, for the rows, events and certificates of any run.
MIN_FREE_BYTES = 16 * 1024 * 1024


class DiskTooSmall(ValueError):
    """The database's disk has less free space than a run needs."""


def folder(path: str | Path) -> Path:
    """The folder of the database file `path` (the file may not exist yet)."""
    return Path(os.path.abspath(path)).parent


def mount_point(path: str | Path) -> Path:
    p = folder(path)
    while not os.path.ismount(p) and p != p.parent:
        p = p.parent
    return p


def free_bytes(path: str | Path) -> int:
    """Bytes free for the station's user on the disk holding the database `path`."""
    return shutil.disk_usage(folder(path)).free


def human(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def describe(path: str | Path) -> str:
    """The database's disk and its free space, for messages: 'the disk at FOLDER (mounted
    at MOUNT): N free of SIZE'."""
    try:
        usage = shutil.disk_usage(folder(path))
    except OSError as e:
        return f"the disk at {folder(path)} (its free space unknown: {e})"
    return (f"the disk at {folder(path)} (mounted at {mount_point(path)}): "
            f"{human(usage.free)} free of {human(usage.total)}")


def expected_run_bytes(duration_s: float, rate_hz: float, slots: int) -> int:
    """The raw data a run of `duration_s` (IMU time) at `rate_hz` on `slots` units stores."""
    return int(duration_s * rate_hz * slots * BYTES_PER_SAMPLE)


def check_room(path: str | Path, need_bytes: int) -> None:
    """Refuse a run whose expected raw data (`need_bytes`) do not fit with the margin."""
    want = max(int(need_bytes * MARGIN), MIN_FREE_BYTES)
    free = free_bytes(path)
    if free < want:
        raise DiskTooSmall(
            f"not enough free space for this run in {folder(path)}: {human(free)} free, "
            f"the run needs about {human(need_bytes)} of raw data and the station asks for "
            f"{human(want)} (x{MARGIN:g}, at least {human(MIN_FREE_BYTES)}); free space "
            "on that disk (`srt-station db prune`, older backups) or move the database")


#: The days over which `usage` measures the current rate of raw data.
RATE_DAYS = 7


@dataclass(frozen=True)
class Usage:
    """The database's disk: free and total bytes, the raw data stored per day over the
    last `RATE_DAYS` days, and the days the free space lasts at that rate (None: no raw
    data stored in those days)."""

    folder: str
    free_bytes: int
    total_bytes: int
    bytes_per_day: float
    days_left: float | None

    def describe(self) -> str:
        rate = (f"{human(self.bytes_per_day)} of raw data a day over the last {RATE_DAYS} "
                f"days: {self.days_left:.0f} days left" if self.days_left is not None
                else f"no raw data stored in the last {RATE_DAYS} days")
        return (f"{self.folder}: {human(self.free_bytes)} free of {human(self.total_bytes)}; "
                f"{rate}")

    def as_dict(self) -> dict:
        return {"folder": self.folder, "free_bytes": self.free_bytes,
                "total_bytes": self.total_bytes, "bytes_per_day": self.bytes_per_day,
                "days_left": self.days_left, "description": self.describe()}


def usage(db: Database) -> Usage:
    """The free space of the database's disk and how long it lasts at the current rate."""
    since = (datetime.now(UTC) - timedelta(days=RATE_DAYS)).isoformat().replace("+00:00", "Z")
    row = db.query_one(
        "SELECT COALESCE(SUM(COALESCE(length(packets), 0) + COALESCE(length(arrays), 0)), 0) "
        "FROM raw_chunks WHERE run_id IN (SELECT id FROM runs WHERE started_at >= ?)",
        (since,))
    per_day = float(row[0] if row else 0) / RATE_DAYS
    du = shutil.disk_usage(folder(db.path))
    return Usage(str(folder(db.path)), du.free, du.total, per_day,
                 du.free / per_day if per_day > 0 else None)
