"""The disk the database lives on: its free space, named for the operator, and the check
before a run that the run's raw data will fit.

    describe(path)                     # "the disk at /var/lib/srt (mounted at /): 3.1 GB free"
    free_bytes(path)                   # bytes a non-root writer may still use
    check_room(path, need_bytes)       # raises DiskTooSmall naming the folder and the figures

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
from pathlib import Path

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
