"""Fixture link latency on loopback: a full status read and a command handshake, against
one raw Modbus register read (the baseline) measured in the same run."""

from __future__ import annotations

import asyncio
import time

from pymodbus.client import AsyncModbusTcpClient

from station.fixture.client import ModbusFixture
from station.fixture.settings import FixtureSettings
from station.sim.clock import SimClock
from station.sim.fixture_server import SimulatedFixture
from station.sim.physics.fixture_model import FixtureTruth

N = 300


async def _run() -> None:
    async with SimulatedFixture(FixtureTruth(), SimClock(1.0).now) as sim:
        raw = AsyncModbusTcpClient("127.0.0.1", port=sim.port)
        await raw.connect()
        t0 = time.perf_counter()
        for _ in range(N):
            await raw.read_holding_registers(0x010, count=1, device_id=1)
        t_raw = (time.perf_counter() - t0) / N
        raw.close()

        fx = ModbusFixture(FixtureSettings(port=sim.port, heartbeat_timeout_ms=0))
        await fx.connect()
        await fx.stop_heartbeat()  # measure the requests alone
        await fx.enable()
        t0 = time.perf_counter()
        for _ in range(N):
            await fx.status()
        t_status = (time.perf_counter() - t0) / N
        t0 = time.perf_counter()
        for _ in range(N):
            await fx.move_relative("inner", 0.0, 30.0, 60.0)
        t_cmd = (time.perf_counter() - t0) / N
        await fx.close()
    print(f"raw read of 1 register (baseline): {t_raw * 1e3:7.3f} ms")
    print(f"status() (3 reads, decoded):       {t_status * 1e3:7.3f} ms  "
          f"ratio {t_status / t_raw:5.2f}")
    print(f"command handshake (move_relative): {t_cmd * 1e3:7.3f} ms  ratio {t_cmd / t_raw:5.2f}")


def main() -> None:
    asyncio.run(_run())


if __name__ == "__main__":
    main()
