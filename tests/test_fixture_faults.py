"""Typed fixture faults from the fault code (station.fixture.errors.fixture_fault), and what
the runner makes of each (station.runner.faults.guard)."""

from __future__ import annotations

import pytest

from station.fixture.errors import (
    FixtureConnectionError,
    FixtureEstop,
    FixtureEstopFault,
    FixtureFault,
    FixtureHeartbeatLost,
    fixture_fault,
)
from station.fixture.registers import FAULT_ESTOP, FAULT_HEARTBEAT_LOST
from station.runner.capture import ImuLost, StorageOverflow
from station.runner.faults import RunAborted, SequenceFailed, guard


@pytest.mark.parametrize(("code", "cls"), [(FAULT_HEARTBEAT_LOST, FixtureHeartbeatLost),
                                           (FAULT_ESTOP, FixtureEstopFault), (10, FixtureFault),
                                           (999, FixtureFault)])
def test_factory_types_the_fault_and_keeps_its_message(code: int, cls: type) -> None:
    e = fixture_fault("outer", code)
    assert type(e) is cls and isinstance(e, FixtureFault)
    assert (e.axis, e.code) == ("outer", code)
    assert str(e) == str(FixtureFault("outer", code))


async def _raises(exc: BaseException) -> None:
    raise exc


@pytest.mark.parametrize(("exc", "by"), [
    (fixture_fault("inner", FAULT_HEARTBEAT_LOST), "heartbeat"),
    (fixture_fault("inner", FAULT_ESTOP), "estop"),
    (FixtureEstop(True, False), "estop"),
    (FixtureConnectionError("refused"), "fixture"),
    (ImuLost("no IMU data for 3 s"), "imu"),
    (StorageOverflow("the database x.db has not accepted raw data"), "database"),
])
async def test_guard_aborts_for_what_a_repeat_cannot_fix(exc: BaseException, by: str) -> None:
    with pytest.raises(RunAborted) as e:
        await guard(_raises(exc))
    assert e.value.by == by and str(exc) in e.value.reason


async def test_guard_repeats_the_sequence_after_another_fault() -> None:
    with pytest.raises(SequenceFailed, match=r"outer axis fault 10"):
        await guard(_raises(fixture_fault("outer", 10)))
