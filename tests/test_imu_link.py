"""The reader against the simulated IMU over real links: a pseudo-terminal and TCP."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from station.imu.reader import SerialImuReader
from station.imu.settings import ImuSettings
from station.imu.stream import ImuBlock
from station.sim.imu_device import PtyLink, SimulatedImu, StationarySource, TcpLink

OMEGA = (1e-4, -2e-4, 7.292e-5)  # rad/s
F = (0.1, -0.2, 9.8)  # m/s^2


class Collector:
    """Consumes a subscription in the background and checks block invariants."""

    def __init__(self, reader: SerialImuReader) -> None:
        self.blocks: list[ImuBlock] = []
        self._sub = reader.blocks()
        self._task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        async for b in self._sub:
            self.blocks.append(b)

    async def done(self) -> None:
        await asyncio.wait_for(self._task, 5.0)

    @property
    def samples(self) -> int:
        return sum(b.n for b in self.blocks)


async def _until(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def _start(sim: SimulatedImu, settings: ImuSettings) -> tuple[SerialImuReader, Collector]:
    reader = SerialImuReader(settings, reconnect_initial_s=0.05, reconnect_max_s=0.2)
    await reader.start()
    collector = Collector(reader)
    # Open, and past the discard of input buffered before the open: from here every
    # packet the simulator sends is fresh and counted.
    await _until(lambda: reader.stats.connected and not reader.stats.settling, 5.0,
                 "the reader to open the port")
    if isinstance(sim.link, TcpLink):
        await _until(lambda: sim.link.has_client or sim.link.write(b"") is not None, 5.0,
                     "the TCP client")
    sim.start()
    return reader, collector


def _check_blocks(blocks: list[ImuBlock], rate: float, packet_size: int) -> None:
    expected_index = None
    for b in blocks:
        if expected_index is not None:
            assert b.first_index == expected_index + b.missing_before
        np.testing.assert_allclose(b.t, (b.first_index + 1 + np.arange(b.n)) / rate)
        assert len(b.raw) == b.n * packet_size
        assert b.status_ok.all()
        expected_index = b.end_index


async def _until_imu_time(sim: SimulatedImu, t: float) -> None:
    """Wait until the simulated IMU's own clock reads `t` seconds."""
    assert sim.clock is not None
    while sim.clock.now() < t:
        await asyncio.sleep(0.02)


@pytest.mark.slow
async def test_pty_2000_hz_30_s_exact_counts_under_faults(tmp_path: Path) -> None:
    # 30 s of the device's clock at 2000 Hz, sent at 4x: 8000 packets per wall second
    # through the pty and the reader, 7.5 s of wall time.
    rate, speed = 2000.0, 4.0
    device = ImuSettings(port="sim", sample_rate_hz=rate)
    sim = SimulatedImu(StationarySource(rate, OMEGA, F), PtyLink(str(tmp_path / "imu")), device,
                       speed=speed)
    path = sim.open()
    reader, collector = await _start(sim, ImuSettings(port=path, sample_rate_hz=rate))
    try:
        # 30 s of data: clean for 10 s, then faults spread over the next 20 s.
        await _until_imu_time(sim, 10.0)
        s = reader.stats
        assert s.missing == 0 and s.crc_errors == 0 and s.garbage_bytes == 0
        # The reader keeps up: the device's packets per wall second, within 5 %.
        assert 0.95 * rate * speed < s.rate_hz < 1.05 * rate * speed
        faults = [
            lambda: sim.corrupt(3), lambda: sim.drop(7), lambda: sim.garbage(100),
            lambda: sim.corrupt(1), lambda: sim.pause(0.3), lambda: sim.drop(120),
            lambda: sim.garbage(5), lambda: sim.corrupt(2),
        ]
        for i, fault in enumerate(faults):
            fault()
            await _until_imu_time(sim, 10.0 + 2.5 * (i + 1))
        sim.halt()
        c = sim.counts
        await _until(lambda: reader.stats.packets == c.sent, 5.0, "the last packets")
        await reader.stop()
        await collector.done()
    finally:
        sim.stop()
    s = reader.stats
    assert c.produced >= 30 * rate * 0.95
    assert c.unsent == 0 and c.corrupted == 6 and c.dropped == 127
    assert s.packets == c.sent == c.produced - c.dropped - c.corrupted
    assert s.crc_errors == c.corrupted
    assert s.missing == c.dropped + c.corrupted
    assert s.garbage_bytes == c.garbage_bytes + c.corrupted * 36 == 105 + 6 * 36
    assert s.resyncs == 3 + 2  # three corruption bursts, two garbage bursts; none for drops
    assert s.reconnects == 0 and s.false_headers == 0
    assert s.last_index == c.produced - 1
    assert collector.samples == s.packets
    _check_blocks(collector.blocks, rate, 36)
    assert sum(b.missing_before for b in collector.blocks) == s.missing
    assert sum(b.crc_errors_before for b in collector.blocks) == s.crc_errors
    dtheta = np.concatenate([b.dtheta for b in collector.blocks])
    dv = np.concatenate([b.dv for b in collector.blocks])
    # float32 fields: relative error below 2^-23 of each value.
    np.testing.assert_allclose(dtheta, np.tile(np.array(OMEGA) / rate, (len(dtheta), 1)),
                               rtol=1.2e-7)
    np.testing.assert_allclose(dv, np.tile(np.array(F) / rate, (len(dv), 1)), rtol=1.2e-7)


async def test_stim300_over_tcp_exact_counts() -> None:
    rate = 1000.0
    device = ImuSettings(port="sim", codec="stim300", sample_rate_hz=rate)
    sim = SimulatedImu(StationarySource(rate, OMEGA, F), TcpLink(), device, speed=4.0)
    url = sim.open()
    reader, collector = await _start(
        sim, ImuSettings(port=url, codec="stim300", sample_rate_hz=rate)
    )
    try:
        await asyncio.sleep(0.5)
        sim.corrupt(2)
        await asyncio.sleep(0.3)
        # The counter steps by 2 at 1000 Hz: 128 samples to a wrap; more would be ambiguous.
        sim.drop(100)
        await asyncio.sleep(0.3)
        sim.garbage(64)
        await asyncio.sleep(0.5)
        sim.halt()
        c = sim.counts
        await _until(lambda: reader.stats.packets == c.sent, 5.0, "the last packets")
        await reader.stop()
        await collector.done()
    finally:
        sim.stop()
    s = reader.stats
    assert c.unsent == 0
    assert s.packets == c.sent and s.crc_errors == 2 and s.missing == 102
    assert s.garbage_bytes == 64 + 2 * 38 and s.resyncs == 2
    assert s.last_index == c.produced - 1
    _check_blocks(collector.blocks, rate, 38)
    dtheta = np.concatenate([b.dtheta for b in collector.blocks])
    lsb = np.radians(2.0**-21)
    assert np.max(np.abs(dtheta - np.array(OMEGA) / rate)) <= lsb / 2


@pytest.mark.parametrize("kind", ["pty", "tcp"])
async def test_reconnect_after_disconnect(kind: str, tmp_path: Path) -> None:
    rate = 1000.0
    link = PtyLink(str(tmp_path / "imu")) if kind == "pty" else TcpLink()
    device = ImuSettings(port="sim", sample_rate_hz=rate)
    sim = SimulatedImu(StationarySource(rate, OMEGA, F), link, device)
    address = sim.open()
    reader, collector = await _start(sim, ImuSettings(port=address, sample_rate_hz=rate))
    try:
        await _until(lambda: reader.stats.packets > 500, 5.0, "data")
        sim.disconnect(0.4)
        await _until(lambda: reader.stats.disconnects == 1, 5.0, "the reader to see the loss")
        assert "lost" in (reader.stats.last_error or "")
        await _until(lambda: reader.stats.reconnects == 1, 5.0, "the reconnect")
        before = reader.stats.packets
        await _until(lambda: reader.stats.packets > before + 500, 5.0, "data after reconnect")
        sim.halt()
        await asyncio.sleep(0.3)
        await reader.stop()
        await collector.done()
    finally:
        sim.stop()
    s, c = reader.stats, sim.counts
    assert s.reconnects == 1 and s.disconnects == 1 and c.disconnects == 1
    # The index after the outage is an estimate; it must agree with the counter and be
    # within one counter wrap of the truth.
    truth = c.produced - 1
    assert (s.last_index - truth) % 128 == 0 and abs(s.last_index - truth) <= 128
    assert s.packets + s.missing == s.last_index + 1
    gap_blocks = [b for b in collector.blocks if b.reconnected_before]
    assert len(gap_blocks) == 1 and gap_blocks[0].missing_before >= c.unsent - 128
    _check_blocks(collector.blocks, rate, 36)


async def test_missing_port_gives_clear_error_and_keeps_trying(tmp_path: Path) -> None:
    port = str(tmp_path / "no-such-imu")
    reader = SerialImuReader(ImuSettings(port=port), reconnect_initial_s=0.05)
    await reader.start()
    try:
        await _until(lambda: reader.stats.last_error is not None, 3.0, "an error")
        err = reader.stats.last_error
        assert err is not None and port in err and "retrying" in err
        assert not reader.stats.connected
        # The device appears at that path: the reader picks it up.
        sim = SimulatedImu(StationarySource(1000.0), PtyLink(port))
        sim.start()
        try:
            await _until(lambda: reader.stats.packets > 100, 5.0, "data once the port exists")
        finally:
            sim.stop()
    finally:
        await reader.stop()


async def test_wrong_codec_is_named_in_the_error() -> None:
    sim = SimulatedImu(StationarySource(1000.0), PtyLink(), ImuSettings(port="sim"), speed=4.0)
    reader = SerialImuReader(ImuSettings(port=sim.open(), codec="stim300"))
    await reader.start()
    try:
        await _until(lambda: reader.stats.connected, 5.0, "the port")
        sim.start()
        # What arrives while the reader still discards the burst of an opened line
        # (stats.settling) is stale, not framed: wait for bytes framed after it.
        await _until(lambda: not reader.stats.settling
                     and reader.stats.bytes_received - reader.stats.stale_bytes > 8192,
                     20.0, "bytes after the stale burst")
    finally:
        sim.stop()
        await reader.stop()
    s = reader.stats
    assert s.packets == 0 and s.garbage_bytes > 4096
    # The bytes frame as the other codec: that is named as the setting to change.
    assert s.config_error == s.last_error
    assert "the IMU data frame as codec = 'kvh1750'" in (s.last_error or "")
    assert "set that in [imu]" in (s.last_error or "")


class NumberedSource:
    """Gyro x carries the sample number (1e-6 rad per sample number, f32-exact here)."""

    def __init__(self, rate: float) -> None:
        self.rate = rate
        self.count = 0

    def generate(self, n: int):
        k = self.count + np.arange(n)
        self.count += n
        dtheta = np.zeros((n, 3))
        dtheta[:, 0] = k * 1e-6
        dv = np.tile([0.0, 0.0, 9.80665 / self.rate], (n, 1))
        return (k + 1) / self.rate, dtheta, dv


async def test_input_buffered_before_the_open_is_discarded_and_measured(tmp_path: Path) -> None:
    # The device sends for a second before the station opens the port: the pty's buffer
    # fills and the rest waits at the device, as it would in a serial device server or
    # behind a blocked writer. What arrives right after the open is that backlog.
    rate, speed = 1000.0, 4.0
    sim = SimulatedImu(NumberedSource(rate), PtyLink(str(tmp_path / "imu")),
                       ImuSettings(port="sim", sample_rate_hz=rate), speed=speed)
    path = sim.start()
    await asyncio.sleep(1.0)
    produced_at_open = sim.counts.produced
    reader = SerialImuReader(ImuSettings(port=path, sample_rate_hz=rate))
    await reader.start()
    collector = Collector(reader)
    try:
        await _until(lambda: reader.stats.packets > 500, 5.0, "fresh data")
    finally:
        sim.stop()
        await reader.stop()
        await collector.done()
    first = collector.blocks[0]
    k_first = round(float(first.dtheta[0, 0]) / 1e-6)
    s = reader.stats
    stale_s = s.stale_bytes_last / 36 / (rate * speed)
    print(f"\nproduced before the open {produced_at_open} samples; discarded at open "
          f"{s.stale_bytes_last} bytes = {stale_s:.2f} s of data; first kept sample {k_first}")
    # The first sample kept was produced after the port was opened, within the
    # discard window (0.1 s at 4x) and some slack for a loaded machine.
    assert produced_at_open <= k_first <= produced_at_open + 0.6 * rate * speed
    # The backlog is measured: the pty's buffer at least and what the device had queued
    # behind it until the line fell quiet for the reader (20 ms of wall time, so on a
    # loaded machine the device thread may end it early: 200 packets, not all 4,000).
    assert s.stale_bytes_last >= 36 * 200 and s.stale_bytes == s.stale_bytes_last
    assert first.first_index == 0 and s.missing == 0
