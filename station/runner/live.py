"""What people watching a run see: its state, step, tiles and result, and the events.

`LiveRun` holds the observable state of one run (what `CalibrationRun.snapshot()` and the
operator panel show) and publishes every change as an `Event` on the bus; events worth
keeping are also stored, queued for the writer thread in order (station.runner.storage),
so publishing never waits for the database.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from station.runner.events import Event, EventBus
from station.runner.schedule import Schedule
from station.runner.storage import RunStore
from station.states import Outcome, RunState, TileState
from station.store import events as ev_store

log = logging.getLogger(__name__)


class LiveRun:
    def __init__(self, bus: EventBus, store: RunStore,
                 sample_index: Callable[[], int | None]) -> None:
        self.bus = bus
        self.store = store
        self.sample_index = sample_index
        self.run_id: int | None = None
        self.state = RunState.STARTING
        self.step = "starting"
        self.tiles: dict[str, dict[str, Any]] = {}
        self.fixture_angles: dict[str, float] = {"inner": 0.0, "outer": 0.0}
        self.time_left_s = 0.0
        self.schedule: Schedule | None = None
        self.outcome: Outcome | None = None
        self.reasons: list[str] = []
        #: The FAIL waits for an engineer's approval of these reasons (nothing else failed).
        self.approval: list[str] = []
        self.instructions: list[str] = []
        #: Conditions the operator should know of while they last (e.g. a locked database).
        self.warnings: dict[str, str] = {}

    def emit(self, kind: str, message: str, *, level: str = "info", store: bool = True,
             **data: Any) -> None:
        """Publish an event; `store`: also keep it in the run's events table."""
        idx = self.sample_index()
        e = Event(kind, message, self.run_id, level, idx, data)
        if store and self.run_id is not None:
            run_id = self.run_id
            self.store.write_later(lambda conn: ev_store.add_event(
                conn, run_id=run_id, kind=kind, message=message, level=level,
                sample_index=idx, data=data, ts=e.ts))
        self.bus.publish(e)

    def set_state(self, state: RunState, step: str) -> None:
        self.state = state
        self.step = step
        self.emit("state", step, state=state)

    def progress(self, step: str, duration_s: float) -> None:
        self.step = step
        self.emit("progress", step, store=False, time_left_s=self.time_left_s,
                  duration_s=duration_s)

    def tile(self, key: str, state: TileState, **extra: Any) -> None:
        t = self.tiles.get(key)
        if t is None:
            return
        t["state"] = state
        t.update(extra)
        self.emit("sequence", f"sequence {t['id']} ({key}): {state}", store=False,
                  key=key, state=state, **extra)

    def warn(self, topic: str, message: str | None) -> None:
        """Show `message` on the panel under `topic` until it is replaced or cleared (None)."""
        if message is None:
            self.warnings.pop(topic, None)
        else:
            self.warnings[topic] = message

    def instruct(self, *lines: str) -> None:
        self.instructions = list(lines)
        for line in lines:
            self.emit("instruction", line)
