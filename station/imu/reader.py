"""`SerialImuReader`: the asyncio IMU reader over pyserial-asyncio-fast.

Opens the port (device path, pty, or `socket://host:port`) in the background, frames and
checks packets as they arrive (station.imu.framer), decodes them in batches, puts them
on the IMU sample clock from the sequence counter (which steps by `counter_step` per
sample: 2000 / rate for a STIM300), converts them to SI increments and publishes
contiguous `ImuBlock`s (station.imu.stream). A lost port is reported in
`stats.last_error` and re-opened with exponential back-off; every reconnect is counted.
All work per read is vectorised numpy over the packets of that read, so the event loop
is never held for long.

Each connection begins with two guards:

- Stale input. The port's own flush at open (pyserial) empties the operating system's
  buffer, but data buffered before the open further up the line (a serial device
  server's port buffer, a USB adapter's FIFO, a device's writer blocked on a full line)
  arrive right after it, in a burst. The reader discards input until the line has been
  quiet for QUIET_S or for at most `settings.stale_window_s`, and counts it
  (`stats.stale_bytes`): the sample clock starts with fresh data.
- Settings against the data. The first START_PACKETS packets are held back and checked
  (station.imu.startcheck: counter step, framing, 1 g at start); a contradiction is one
  `ImuConfigError` naming the setting, and nothing is published. A diagnostic reader
  (`refuse_mismatch=False`, `imu monitor`) publishes what arrives all the same and keeps
  the contradiction as `stats.config_warning`: finding wrong settings is what it is for.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import time
from collections import deque

import numpy as np
import serial
import serial_asyncio_fast

from station.imu import startcheck
from station.imu.codec import SampleBatch
from station.imu.framer import Framer
from station.imu.settings import ImuSettings
from station.imu.stream import ImuBlock, ImuConfigError, ImuStats, ImuStream, sample_time

READ_SIZE = 65536
QUIET_S = 0.02  # at open: the line quiet this long means the stale burst is over
RELEASE_S = 0.25  # held packets are checked and published after this at the latest


class _Link(asyncio.Protocol):
    """One open connection; hands bytes to the reader and reports the loss."""

    def __init__(self, reader: SerialImuReader) -> None:
        self.reader = reader
        self.lost: asyncio.Future[BaseException | None] = (
            asyncio.get_running_loop().create_future()
        )

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # SerialTransport reads at most 1024 bytes per wake-up (its own TODO asks for
        # more); at a 50x simulator speed that is ~1800 reads/s, each a numpy batch.
        # Larger reads take whatever has arrived, so fewer, bigger batches.
        if hasattr(transport, "_max_read_size"):
            transport._max_read_size = READ_SIZE  # type: ignore[attr-defined]

    def data_received(self, data: bytes) -> None:
        self.reader._on_data(data)

    def eof_received(self) -> bool:
        return False  # close the transport: a device that hangs up is a lost link

    def connection_lost(self, exc: BaseException | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)


class SerialImuReader(ImuStream):
    """An `ImuStream` reading a serial IMU described by `settings`.

    reconnect_initial_s / reconnect_max_s: back-off between attempts to (re)open the port,
    doubled after each failure. rate_window_s: window of `stats.rate_hz`.
    refuse_mismatch: data that contradict the settings end the stream (the station's
    reader); False: they are published anyway with a warning (the technician's monitor).
    """

    def __init__(
        self,
        settings: ImuSettings,
        *,
        reconnect_initial_s: float = 0.1,
        reconnect_max_s: float = 2.0,
        rate_window_s: float = 1.0,
        refuse_mismatch: bool = True,
    ) -> None:
        super().__init__()
        self.settings = settings
        self.codec = settings.make_codec()
        self.sample_rate_hz = settings.sample_rate_hz
        self._step = settings.counter_step
        self._wrap = self.codec.counter_modulus // self._step  # samples per counter wrap
        self.reconnect_initial_s = reconnect_initial_s
        self.reconnect_max_s = reconnect_max_s
        self.rate_window_s = rate_window_s
        self.refuse_mismatch = refuse_mismatch
        self._config_warning: str | None = None
        self._framer = Framer(self.codec)
        self._task: asyncio.Task[None] | None = None
        self._transport: asyncio.BaseTransport | None = None
        self._link: _Link | None = None
        self._stopping = False
        # sample clock
        self._last_index = -1
        self._last_counter: int | None = None
        self._reconnect_pending = False
        # statistics
        self._packets = 0
        self._missing = 0
        self._bytes = 0
        self._reconnects = 0
        self._disconnects = 0
        self._connected = False
        self._ever_connected = False
        self._last_error: str | None = None
        self._loss: str | None = None  # why the link is down, until it is re-opened
        self._said_no_packets = False
        self._bad_status = 0
        self._last_packet_at: float | None = None
        self._rate_before_loss: float | None = None
        self._window: deque[tuple[float, int]] = deque()
        self._connected_at = 0.0
        # the two guards at the start of each connection (module docstring)
        self._settling = False
        self._settle_deadline = 0.0
        self._last_stale_at = 0.0
        self._stale_bytes = 0
        self._stale_last = 0
        self._checking = False
        self._held: list[tuple[np.ndarray, np.ndarray]] = []
        self._held_n = 0
        self._probe = bytearray()
        self._resyncs_at_open = 0
        self._gravity_misses = 0
        self._release_timer: asyncio.TimerHandle | None = None
        self._config_error: str | None = None
        self._latency: float | None = None

    # -- ImuStream --------------------------------------------------------------------

    async def start(self) -> None:
        if self._task is not None:
            raise RuntimeError("SerialImuReader.start() called twice")
        self._stopping = False
        self._task = asyncio.create_task(self._run(), name=f"imu-reader {self.settings.port}")

    async def stop(self) -> None:
        self._stopping = True
        self._release_held()  # a short stream's packets are still delivered
        if self._transport is not None and not self._transport.is_closing():
            self._transport.close()
        if self._link is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._link.lost), 2.0)
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self._connected = False
        self._finish()

    @property
    def stats(self) -> ImuStats:
        now = time.monotonic()
        c = self._framer.counts
        return ImuStats(
            packets=self._packets,
            crc_errors=c.crc_errors,
            missing=self._missing,
            bad_status=self._bad_status,
            resyncs=c.resyncs,
            garbage_bytes=c.garbage_bytes,
            false_headers=c.false_headers,
            bytes_received=self._bytes,
            rate_hz=self._rate(now),
            window_s=self.rate_window_s,
            reconnects=self._reconnects,
            disconnects=self._disconnects,
            connected=self._connected,
            last_error=self._last_error,
            last_index=self._last_index,
            seconds_since_data=(
                None if self._last_packet_at is None else now - self._last_packet_at
            ),
            stale_bytes=self._stale_bytes,
            stale_bytes_last=self._stale_last,
            settling=self._settling,
            config_error=self._config_error,
            config_warning=self._config_warning,
            latency_us=self._latency,
        )

    # -- connection ---------------------------------------------------------------------

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        port = self.settings.port
        delay = self.reconnect_initial_s
        while not self._stopping:
            try:
                transport, link = await serial_asyncio_fast.create_serial_connection(
                    loop, lambda: _Link(self), port, baudrate=self.settings.baud
                )
            except (serial.SerialException, OSError, ValueError) as e:
                lost = f"{self._loss} and " if self._loss else ""
                self._last_error = (
                    f"{lost}cannot open IMU port {port}: {e}; check the cable and the port "
                    f"setting; retrying in {delay:.1f} s"
                )
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.reconnect_max_s)
                continue
            assert isinstance(link, _Link)
            self._transport, self._link = transport, link
            self._framer.reset()
            self._opened()  # before the first read (the transport reads from the next step)
            self._connected = True
            self._connected_at = time.monotonic()
            if self._ever_connected:
                self._reconnects += 1
                self._reconnect_pending = self._last_counter is not None
                self._last_error = (
                    f"{self._loss}; re-opened (reconnect {self._reconnects})"
                )
                self._loss = None
            self._ever_connected = True
            delay = self.reconnect_initial_s
            exc = await link.lost
            # The rate over the connection's own time span, so measured before marking it
            # closed; it sizes the gap across the outage (see _estimate_step).
            self._rate_before_loss = self._rate(time.monotonic()) or None
            self._connected = False
            self._transport = None
            if self._stopping:
                break
            self._disconnects += 1
            why = exc if exc is not None else "closed by the other end"
            self._loss = f"IMU link {port} lost ({why})"
            self._last_error = f"{self._loss}; reconnecting"

    # -- data -----------------------------------------------------------------------------

    def _rate(self, now: float) -> float:
        w = self.rate_window_s
        while self._window and self._window[0][0] < now - w:
            self._window.popleft()
        count = sum(n for _, n in self._window)
        span = min(w, now - self._connected_at) if self._connected else w
        return count / span if span > 0.05 else 0.0

    def _opened(self) -> None:
        """A connection is made: discard the stale burst, then check the first packets."""
        now = time.monotonic()
        self._stale_last = 0
        self._settling = self.settings.stale_window_s > 0
        self._settle_deadline = now + self.settings.stale_window_s
        self._last_stale_at = now
        self._checking = True
        self._held, self._held_n = [], 0
        self._probe = bytearray()
        self._resyncs_at_open = self._framer.counts.resyncs
        self._gravity_misses = 0
        if self._settling:
            asyncio.get_running_loop().call_later(QUIET_S, self._settle_tick)

    def _settle_tick(self) -> None:
        now = time.monotonic()
        if not self._settling:
            return
        if now - self._last_stale_at >= QUIET_S or now >= self._settle_deadline:
            self._settling = False
        else:
            asyncio.get_running_loop().call_later(QUIET_S, self._settle_tick)

    def _on_data(self, data: bytes) -> None:
        self._bytes += len(data)
        if self._config_error is not None:
            return  # nothing is published under settings the data contradict
        if self._settling:
            now = time.monotonic()
            if now < self._settle_deadline and now - self._last_stale_at < QUIET_S:
                self._stale_last += len(data)
                self._stale_bytes += len(data)
                self._last_stale_at = now
                return
            self._settling = False
        rows, crc_before = self._framer.feed(data)
        if self._checking:
            self._hold(data, rows, crc_before)
        elif len(rows):
            self._on_packets(rows, crc_before, time.monotonic())

    def _hold(self, data: bytes, rows: np.ndarray, crc_before: np.ndarray) -> None:
        if len(self._probe) < startcheck.PROBE_BYTES:
            self._probe += data[: startcheck.PROBE_BYTES - len(self._probe)]
        if len(rows):
            self._held.append((rows, crc_before))
            self._held_n += len(rows)
            if self._release_timer is None:
                self._release_timer = asyncio.get_running_loop().call_later(
                    RELEASE_S, self._release_held)
        if self._held_n >= startcheck.START_PACKETS:
            self._release_held()
        elif (len(self._probe) >= startcheck.PROBE_BYTES and self._held_n < 8
              and self._config_warning is None):
            # Bytes but (almost) no packets: the usual cause is a wrong codec, termination
            # or baud rate.
            error = startcheck.diagnose_framing(self.settings, bytes(self._probe))
            if error is not None:
                self._set_config_error(error)
            elif not self._said_no_packets:
                self._said_no_packets = True
                self._last_error = (
                    f"receiving bytes on {self.settings.port} but no valid "
                    f"{self.codec.name} packets: check the codec and baud settings "
                    f"({self.settings.baud} baud)"
                )

    def _release_held(self) -> None:
        """Check the held packets against the settings, then publish them."""
        if self._release_timer is not None:
            self._release_timer.cancel()
            self._release_timer = None
        if not self._checking or not self._held or self._config_error is not None:
            return
        held, self._held, self._held_n = self._held, [], 0
        rows = np.concatenate([r for r, _ in held])
        error = None
        if self._framer.counts.resyncs - self._resyncs_at_open >= max(2, len(rows) // 4):
            error = startcheck.diagnose_framing(self.settings, bytes(self._probe))
        batch = self.codec.decode_batch(rows)
        error = error or startcheck.check_counter_step(self.settings, batch.counter,
                                                       self.codec.counter_modulus)
        if error is None and (gravity := startcheck.check_gravity(self.settings, batch)):
            # A unit being handled can read anything for a moment; a wrong setting reads
            # the same wrong value every time. Judge again on fresh packets, a few times.
            self._gravity_misses += 1
            if (self._gravity_misses < startcheck.GRAVITY_TRIES and not self._stopping
                    and self.refuse_mismatch):
                self._last_error = f"{gravity} (checking again)"
                return  # these packets are dropped: nothing is published unconfirmed
            error = gravity
        if error is not None:
            self._set_config_error(error)
            if self.refuse_mismatch:
                return
        self._checking = False
        now = time.monotonic()
        for r, before in held:
            self._on_packets(r, before, now)

    def _set_config_error(self, message: str) -> None:
        if not self.refuse_mismatch:  # shown, and what arrives is published all the same
            self._config_warning = self._last_error = message
            return
        self._config_error = message
        self._last_error = message
        self._held, self._held_n, self._checking = [], 0, False
        self._fail(ImuConfigError(message))

    def _samples_between(self, d: np.ndarray) -> np.ndarray:
        """Samples from one packet to the next, from counter increments mod the modulus:
        the increment over the counter step, a whole wrap when the counter repeats."""
        samples = (d + self._step // 2) // self._step
        return np.where(samples == 0, self._wrap, samples)

    def _on_packets(self, rows: np.ndarray, crc_before: np.ndarray, now: float) -> None:
        codec = self.codec
        batch: SampleBatch = codec.decode_batch(rows)
        counter = batch.counter
        n = len(counter)
        modulus = codec.counter_modulus
        gaps = np.zeros(n, dtype=np.int64)
        if self._step == 1:
            gaps[1:] = (np.diff(counter) - 1) % modulus
        else:
            gaps[1:] = self._samples_between(np.diff(counter) % modulus) - 1
        reconnected = False
        if self._last_counter is not None:
            d = int((counter[0] - self._last_counter) % modulus)
            step = int(self._samples_between(np.array([d]))[0]) if d else 0
            if self._reconnect_pending:
                step = self._estimate_step(step % self._wrap, now)
                reconnected = True
                self._reconnect_pending = False
            else:
                step = step or self._wrap  # same counter again: a whole wrap was lost
            gaps[0] = step - 1
        index = self._last_index + np.arange(1, n + 1) + np.cumsum(gaps)
        dtheta, dv = self.settings.to_increments(batch.gyro, batch.accel)
        t = sample_time(index, self.sample_rate_hz)
        status_ok = codec.status_ok(batch.status)
        self._bad_status += int(n - np.count_nonzero(status_ok))
        starts = np.flatnonzero((gaps > 0) | (crc_before > 0))
        if len(starts) == 0 or starts[0] != 0:
            starts = np.concatenate(([0], starts))
        bounds = [*starts.tolist(), n]
        for a, b in itertools.pairwise(bounds):
            self._publish(
                ImuBlock(
                    first_index=int(index[a]),
                    t=t[a:b],
                    dtheta=dtheta[a:b],
                    dv=dv[a:b],
                    counter=counter[a:b],
                    status=batch.status[a:b],
                    status_ok=status_ok[a:b],
                    temperature=batch.temperature[a:b],
                    raw=rows[a:b].tobytes(),
                    missing_before=int(gaps[a]),
                    crc_errors_before=int(crc_before[a]),
                    reconnected_before=reconnected and a == 0,
                )
            )
        self._packets += n
        self._missing += int(gaps.sum())
        self._last_index = int(index[-1])
        self._last_counter = int(counter[-1])
        self._last_packet_at = now
        self._window.append((now, n))
        if batch.latency_us is not None:
            self._latency = float(batch.latency_us[-1])

    def _estimate_step(self, step_mod: int, now: float) -> int:
        """Index step across an outage: congruent to the counter step (in samples, mod
        the samples of one counter wrap), nearest to the samples the device sent
        meanwhile at the rate seen before the loss."""
        modulus = self._wrap
        rate = self._rate_before_loss or self.sample_rate_hz
        elapsed = now - (self._last_packet_at or now)
        expected = elapsed * rate
        step = step_mod or modulus
        k = max(0, round((expected - step) / modulus))
        return step + k * modulus
