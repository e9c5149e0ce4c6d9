"""The runner's check that a fixture move shows in the IMU data (SequencePass.
_wait_motion_seen), on the real reader over a pty: a turn late in the data is waited for
while the data show it in progress, and a give-up says what the data show."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from station.config import load_profile
from station.imu.reader import SerialImuReader
from station.imu.settings import STANDARD_GRAVITY, ImuSettings
from station.runner.capture import Recorder
from station.runner.context import RunContext
from station.runner.faults import SequenceFailed
from station.runner.schedule import move_time
from station.runner.step import SequencePass
from station.runner.storage import RunStore
from station.sim.imu_device import PtyLink, SimulatedImu
from station.srt.earth import Site
from station.store.db import open_database

RATE, SPEED = 100.0, 200.0
PROFILE = load_profile()
ANGLE = 360.0
MOVE_S = move_time(ANGLE, PROFILE.rate_dps, PROFILE.acc_dps2)
#: Data in which the turn must begin, counted from the command (the check's budget).
BEGIN_S = 3.0 * MOVE_S + PROFILE.still_timeout_s + 120.0


class TurnSource:
    """At rest (1 g on z); once armed, a turn about z of `turn_deg` at the profile's rate
    that begins `begin_s` after the samples made so far."""

    def __init__(self, turn_deg: float) -> None:
        self.turn_deg, self.count = turn_deg, 0
        self.k0 = math.inf

    def arm(self, begin_s: float) -> None:
        self.k0 = self.count + round(begin_s * RATE)

    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = self.count + np.arange(n)
        self.count += n
        turning = (k >= self.k0) & (k < self.k0 + self.turn_deg / PROFILE.rate_dps * RATE)
        dtheta = np.zeros((n, 3))
        dtheta[turning, 2] = math.radians(PROFILE.rate_dps) / RATE
        dv = np.tile([0.0, 0.0, STANDARD_GRAVITY / RATE], (n, 1))
        return (k + 1) / RATE, dtheta, dv


async def _wait_turn(tmp_path: Path, begin_s: float, turn_deg: float) -> tuple[int, int]:
    """The check for a 360 deg move commanded at the first data, against a unit whose
    data show `turn_deg` of turn beginning `begin_s` after the start; returns (i_from,
    the recorder's end index)."""
    device = ImuSettings(port="sim", sample_rate_hz=RATE)
    source = TurnSource(turn_deg)
    sim = SimulatedImu(source, PtyLink(str(tmp_path / "imu")), device, speed=SPEED)
    reader = SerialImuReader(ImuSettings(port=sim.open(), sample_rate_hz=RATE))
    await reader.start()
    db = open_database(tmp_path / "station.db")
    rec = Recorder(RunStore(db), 1, reader, chunk_samples=100, keep_samples=round(60 * RATE),
                   sample_rate_hz=RATE)
    await rec.start()
    sim.start()
    ctx = RunContext(1, "SN", "test", PROFILE, Site(45.0, 100.0, 30.0), RATE, False)
    unit = SimpleNamespace(ctx=ctx, recorder=rec)

    async def guard(aw: Awaitable[Any]) -> Any:
        return await aw

    steps = SequencePass(PROFILE, None, guard, None, fixture_timeout_s=10.0)  # type: ignore[arg-type]
    try:
        i_from = await rec.wait_first()
        # The move is commanded now: the turn begins `begin_s` after the samples made so
        # far, which the reader has (nearly: a backlog of a few seconds at most).
        source.arm(begin_s)
        await asyncio.wait_for(steps._wait_motion_seen(unit, i_from, ANGLE, MOVE_S), 60.0)
        return i_from, rec.end_index
    finally:
        sim.stop()
        await rec.stop()
        await reader.stop()
        db.close()


async def test_a_turn_late_in_the_data_is_waited_for_while_it_is_in_progress(
        tmp_path: Path) -> None:
    # The turn begins in the data just before the budget ends and is still turning at
    # its end (the stream lags the fixture by minutes of samples): the check waits.
    i_from, end = await _wait_turn(tmp_path, BEGIN_S - MOVE_S / 2, ANGLE)
    assert end >= i_from + (BEGIN_S - MOVE_S / 2) * RATE


@pytest.mark.parametrize(("begin_s", "turn_deg", "says"), [
    (BEGIN_S + 30.0, ANGLE, r"no turn in the \d+ s of data after the move was commanded, "
     "so the IMU stream is behind the fixture"),
    (5.0, ANGLE / 2, r"the turn began in the data \d+\.\d s after the command, then it "
     r"stopped\): check the unit is fixed to the table"),
])
async def test_a_give_up_says_what_the_data_show(tmp_path: Path, begin_s: float,
                                                 turn_deg: float, says: str) -> None:
    with pytest.raises(SequenceFailed, match=says) as e:
        await _wait_turn(tmp_path, begin_s, turn_deg)
    assert "the IMU saw only" in str(e.value)
