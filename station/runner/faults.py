"""What hardware trouble does to a run: abort it, repeat the sequence, or fail the run.

`guard(step)` runs one fixture or IMU step and translates the drivers' typed errors
(station.fixture.errors, the recorder's ImuLost, the store's StorageFailed) into the runner's
three ways out, so no other module of the runner looks at a driver error:

- `RunAborted(by, reason)`: e-stop, heartbeat lost, the fixture link lost, the IMU lost,
  a write that failed or the raw-data buffer full (the run stays resumable), the
  operator's abort. The fixture is stopped; ABORTED.
- `SequenceFailed`: this attempt's data or motion failed a check (a fixture fault that a
  reset clears, motion in a window, broken IMU data): repeat the sequence.
- `RunFailed`: the run cannot produce a result (a sequence failed too often): FAIL.
"""

from __future__ import annotations

from collections.abc import Awaitable
from typing import TypeVar

from station.fixture.errors import (
    FixtureConnectionError,
    FixtureError,
    FixtureEstop,
    FixtureEstopFault,
    FixtureFault,
    FixtureHeartbeatLost,
)
from station.runner.capture import ImuLost
from station.runner.storage import StorageFailed

T = TypeVar("T")


class RunAborted(Exception):
    def __init__(self, by: str, reason: str) -> None:
        super().__init__(reason)
        self.by = by
        self.reason = reason


class SequenceFailed(Exception):
    """A sequence attempt's data or motion failed a check: repeat it."""


class RunFailed(Exception):
    """The run cannot produce a result (a sequence failed too often): FAIL."""


async def guard(step: Awaitable[T]) -> T:
    """Await a fixture/IMU step, turning hardware failures into abort or retry."""
    try:
        return await step
    except (FixtureEstop, FixtureEstopFault) as e:
        raise RunAborted("estop", str(e)) from e
    except FixtureHeartbeatLost as e:
        raise RunAborted("heartbeat", str(e)) from e
    except FixtureFault as e:
        raise SequenceFailed(str(e)) from e
    except FixtureConnectionError as e:
        raise RunAborted("fixture", f"lost the fixture connection: {e}") from e
    except FixtureError as e:
        raise RunAborted("fixture", str(e)) from e
    except StorageFailed as e:
        raise RunAborted("database", str(e)) from e
    except ImuLost as e:
        raise RunAborted("imu", f"lost the IMU: {e}") from e
