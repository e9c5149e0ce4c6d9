"""The named states of a run, shared by the runner, the store, the operator panel and the API.

Each is a `StrEnum`: its members are the very strings stored in SQLite and sent as JSON,
so `Outcome.PASS == "PASS"` and old rows read back as members (docs/formats.md).
"""

from __future__ import annotations

from enum import StrEnum


class Outcome(StrEnum):
    """How a run ended."""

    PASS = "PASS"
    FAIL = "FAIL"
    ABORTED = "ABORTED"


class RunStatus(StrEnum):
    """The run row's status in the database (`runs.status`)."""

    RUNNING = "running"
    INTERRUPTED = "interrupted"  # cut short by a crash or a stop: can be resumed
    FINISHED = "finished"  # PASS or FAIL
    ABORTED = "aborted"


class RunState(StrEnum):
    """Where a run (or the idle station) is, as the operator panel shows it."""

    IDLE = "idle"
    STARTING = "starting"
    HOMING = "homing"
    SEQUENCES = "sequences"
    PROCESSING = "processing"
    VERIFICATION = "verification"
    FINISHED = "finished"
    ABORTED = "aborted"


class TileState(StrEnum):
    """One sequence's tile on the operator panel."""

    PENDING = "pending"
    MOVING = "moving"
    SETTLING = "settling"
    AVERAGING = "averaging"
    ROTATING = "rotating"
    DONE = "done"
    REPEATED = "repeated"
    FAILED = "failed"


class SequenceStatus(StrEnum):
    """One attempt at one sequence (`sequence_results.status`)."""

    RUNNING = "running"
    OK = "ok"
    FAILED = "failed"


class Phase(StrEnum):
    """The calibration pass, or the verification pass with the new coefficients applied."""

    CALIBRATION = "calibration"
    VERIFICATION = "verification"
