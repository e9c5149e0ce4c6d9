"""A simulated IMU that sends real encoded packets on a pseudo-terminal or a TCP socket.

    source = StationarySource(1000.0)               # or a station.sim.physics.PhysicsModel
    sim = SimulatedImu(source, link=PtyLink(symlink="/tmp/imu0"))
    path = sim.open()                                # where the reader connects
    sim.start()                                      # begins sending, paced on its clock
    sim.corrupt(3); sim.drop(5); sim.garbage(40)     # faults, from any thread
    sim.stop()

Samples are produced on the device's own clock (a `SimClock`, so `speed` 50 runs 50
times faster than the wall clock while nobody holds it): at simulated time T the device has produced
floor(T * rate) samples, each encoded with the next sequence counter. The data come from
any object with `generate(n) -> (t (n,), dtheta (n, 3) rad, dv (n, 3) m/s)`.

Pacing: the clock is shared with the rest of the simulated world (the fixture), and a
device or a reader that falls behind must make the simulation slower, not different.
Samples are made at most a lead's worth at a time, and a device whose samples due are
more than that behind the clock (a machine too slow for the physics) holds the clock
until it has made them. When the link
will not take the backlog (more than `lead_s` of samples plus one production batch wait
in the simulator) the device holds the clock (`SimClock.hold`): no further samples are
due and the fixture's motion and watchdog stand still until the reader has caught up;
then the clock continues from where it stopped. A link nobody has read from yet (a
buffer filling before the port is opened) holds nothing, and what it queued meanwhile
is not counted against the reader that appears (the lead is counted on top of it while
it drains: one slot catching up on minutes of samples must not starve the others).
One from which nobody has read for `stale_s` wall seconds lets go if the reader of
another device on the clock has caught up (this reader is gone: a closed port, a lost
IMU; the other slots go on) and otherwise holds on (the station is stalled as a whole)
for up to `max_stale_s`; then the device behaves as a real one whose line is full. A
`pause()` is the device's own stall and holds nothing.

Like a real device, the simulator keeps transmitting when nobody listens: on a pty the
kernel buffers bytes and the rest wait in the simulator (up to `max_pending_bytes`); on
TCP with no client connected, packets are not sent. Every packet is accounted for in
`counts` (a snapshot of `InjectedCounts`), so tests can compare with the reader's counts.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import math
import os
import random
import socket
import struct
import termios
import threading
import time
import tty
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from station.imu.codec import Codec, SampleBatch
from station.imu.settings import STANDARD_GRAVITY, ImuSettings
from station.sim.clock import SimClock


class SampleSource(Protocol):
    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class StationarySource:
    """A unit at rest: constant angular rate and specific force, no noise.

    omega_radps : (3,) angular rate, rad/s (default zero); f_mps2 : (3,) specific force,
    m/s^2 (default +g on z: the z axis points up, the accelerometer reads +1 g).
    """

    def __init__(
        self,
        sample_rate_hz: float,
        omega_radps: tuple[float, float, float] = (0.0, 0.0, 0.0),
        f_mps2: tuple[float, float, float] = (0.0, 0.0, STANDARD_GRAVITY),
    ) -> None:
        self.sample_rate_hz = float(sample_rate_hz)
        self.omega = np.asarray(omega_radps, dtype=float)
        self.f = np.asarray(f_mps2, dtype=float)
        self.count = 0

    def generate(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dt = 1.0 / self.sample_rate_hz
        t = (self.count + 1 + np.arange(n)) * dt
        self.count += n
        return t, np.tile(self.omega * dt, (n, 1)), np.tile(self.f * dt, (n, 1))


class Link(Protocol):
    """The device side of a serial line."""

    def open(self) -> str:
        """Open (or re-open) and return where a reader connects."""
        ...

    def close(self) -> None: ...

    def write(self, data: bytes | memoryview) -> int | None:
        """Write without blocking; bytes taken (0 when full), None when nobody listens
        (the data are gone, as on a real line)."""
        ...

    def unread(self) -> int | None:
        """Bytes taken by `write` that the reader has not read yet (None: cannot tell)."""
        ...


class PtyLink:
    """A pseudo-terminal; the reader opens the slave (or the stable `symlink` to it).

    The slave is set raw at once and kept open here, so the line settings hold and a
    reader that closes and re-opens it does not hang the pty up. `close()` closes both
    ends (the reader sees the device disappear) and removes the symlink; `open()` makes a
    new pty (a new slave path) and points the symlink at it.
    """

    def __init__(self, symlink: str | None = None) -> None:
        self.symlink = symlink
        self.master: int | None = None
        self.slave: int | None = None
        self.slave_path: str | None = None

    def open(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master, self.slave = master, slave
        self.slave_path = os.ttyname(slave)
        if self.symlink is None:
            return self.slave_path
        tmp = f"{self.symlink}.tmp{os.getpid()}"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.slave_path, tmp)
        os.replace(tmp, self.symlink)  # atomic: a reader never sees a half-made link
        return self.symlink

    def close(self) -> None:
        if self.symlink is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.symlink)
        for fd in (self.master, self.slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master = self.slave = None

    def write(self, data: bytes | memoryview) -> int | None:
        if self.master is None:
            return None
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0

    def unread(self) -> int | None:
        if self.slave is None:
            return None
        try:
            return struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0" * 4))[0]
        except OSError:
            return None


class TcpLink:
    """A TCP server on loopback for pyserial `socket://127.0.0.1:PORT` readers; one client
    at a time. `port=0` picks a free port on the first `open()` and keeps it after."""

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        self.host = host
        self.port = port
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None

    def open(self) -> str:
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((self.host, self.port))
        server.listen(1)
        server.setblocking(False)
        self.server = server
        self.port = server.getsockname()[1]
        return f"socket://{self.host}:{self.port}"

    def close(self) -> None:
        for s in (self.client, self.server):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self.client = self.server = None

    @property
    def has_client(self) -> bool:
        return self.client is not None

    def _accept(self) -> None:
        if self.server is None:
            return
        try:
            client, _ = self.server.accept()
        except (BlockingIOError, InterruptedError):
            return
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.client is not None:
            with contextlib.suppress(OSError):
                self.client.close()
        self.client = client

    def unread(self) -> int | None:
        return None  # what the peer's kernel holds is not known here

    def write(self, data: bytes | memoryview) -> int | None:
        self._accept()
        if self.client is None:
            return None
        try:
            return self.client.send(data)
        except BlockingIOError:
            return 0
        except OSError as e:
            if e.errno not in (errno.EPIPE, errno.ECONNRESET, errno.ENOTCONN):
                raise
            with contextlib.suppress(OSError):
                self.client.close()
            self.client = None
            return None


@dataclass(frozen=True)
class InjectedCounts:
    """What the simulator did, exactly.

    produced: samples generated (the sample number of the next one). sent: packets handed
    to the link intact and valid. corrupted: packets sent with a bad CRC. dropped: samples
    never sent (counter skipped). garbage_bytes / garbage_bursts: junk written between packets (it
    never contains the codec's first header byte, so a reader's counts can be exact).
    unsent: packets lost because nobody listened, the link was down, or the send buffer
    overflowed. pauses, disconnects: faults performed.
    """

    produced: int = 0
    sent: int = 0
    corrupted: int = 0
    dropped: int = 0
    garbage_bytes: int = 0
    garbage_bursts: int = 0
    unsent: int = 0
    pauses: int = 0
    disconnects: int = 0


class SimulatedImu:
    """An IMU on a `Link`, fed by `source`, encoding with the device settings `device`.

    device : ImuSettings of the simulated device (codec, rate, output types; its `port`
        is not used). speed : simulated seconds per wall second (ignored with `clock`).
    clock : a shared SimClock (e.g. the fixture simulator's), else a new one at `start()`.
        Sample k is produced once clock.now() >= k / rate, so the source's first sample
        must start at clock time 0 (a PhysicsModel with t0 = 0 and clock start 0). The
        device holds it while its reader is behind (module docstring).
    """

    tick_s = 0.002
    #: Simulated seconds of samples that may wait for the link, beyond one production
    #: batch, before the device holds the clock.
    lead_s = 0.25
    #: Wall seconds without a reader taking bytes from the full link after which the
    #: device stops holding the clock if another device's reader on the clock has caught
    #: up (this reader is gone; well below the runner's 3 s IMU silence limit, which the
    #: others would reach while it held), and
    stale_s = 1.0
    #: after which it stops holding in any case (a station stalled as a whole is waited
    #: for this long; then the device behaves as one whose line is full).
    max_stale_s = 5.0

    def __init__(
        self,
        source: SampleSource,
        link: Link,
        device: ImuSettings | None = None,
        *,
        speed: float = 1.0,
        clock: SimClock | None = None,
        max_pending_bytes: int = 8 << 20,
        seed: int = 0,
        latency_us: float = 480.0,
        produce_every_s: float = 0.0,
    ) -> None:
        self.source = source
        self.link = link
        self.device = device or ImuSettings(port="sim")
        self.codec: Codec = self.device.make_codec()
        self.rate = self.device.sample_rate_hz
        # As the datasheet has it: a STIM300's counter counts its internal 2000 samples/s,
        # so it steps by 2000 / rate per datagram; the KVH's by one per message.
        self.counter_step = self.device.counter_step
        self.latency_us = latency_us
        #: Samples are computed at most this often (wall s; 0: every tick) and sent every
        #: tick: the physics costs more per call than per sample, so several units at a
        #: high speed are cheaper computed hundreds of samples per call than tens.
        self.produce_every_s = float(produce_every_s)
        self.speed = float(speed)
        self.clock = clock
        self.max_pending_bytes = max_pending_bytes
        self.address: str | None = None
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._counts = InjectedCounts()
        self._corrupt_next = 0
        self._drop_next = 0
        self._garbage_next: list[int] = []
        self._pause_until = 0.0
        self._disconnect_for: float | None = None
        self._down_until: float | None = None
        self._pending = bytearray()
        # (end offset in _pending, valid packets, corrupted packets) of each queued piece
        self._pending_packets: list[tuple[int, int, int]] = []
        # Wall time the link last took bytes after it had been full: someone reads the
        # other end (a buffer filling with nobody reading is not a reader).
        self._read_at = -math.inf
        self._link_full = False
        self._reader_gone = False
        # The backlog found when a reader appears (queued while nobody read) is not the
        # reader falling behind: the lead is counted on top of it, as it drains.
        self._carried = 0
        # What the link held unread at the last look, and the bytes written since.
        self._unread_before = 0
        self._sent_since = 0
        self._lead = 0  # samples of backlog beyond which the clock is held (set at start)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sending = threading.Event()
        self.error: BaseException | None = None

    # -- control (any thread) -------------------------------------------------------------

    def open(self) -> str:
        """Open the link; returns where the reader connects (pty path or socket:// URL)."""
        if self.address is None:
            self.address = self.link.open()
        return self.address

    def start(self) -> str:
        """Open the link if needed and start producing and sending samples."""
        address = self.open()
        if self._thread is None:
            if self.clock is None:
                self.clock = SimClock(self.speed)
            batch_s = self.clock.speed * max(self.tick_s, self.produce_every_s)
            self._lead = math.ceil(self.rate * (self.lead_s + batch_s))
            self._thread = threading.Thread(target=self._run, name="sim-imu", daemon=True)
            self._thread.start()
        return address

    def halt(self, drain_s: float = 2.0) -> None:
        """Stop producing; keep sending what is queued for up to `drain_s` wall seconds.
        The link stays open, so a reader can take the last bytes."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        deadline = time.monotonic() + drain_s
        while self._pending and time.monotonic() < deadline and self._down_until is None:
            self._flush(time.monotonic())
            time.sleep(self.tick_s)

    def stop(self) -> None:
        """Stop producing (sending what is queued) and close the link."""
        self.halt()
        self.link.close()

    @property
    def counts(self) -> InjectedCounts:
        with self._lock:
            return self._counts

    def corrupt(self, n: int = 1) -> None:
        """Send the next n packets with one payload byte flipped (their CRC fails)."""
        with self._lock:
            self._corrupt_next += n

    def drop(self, n: int = 1) -> None:
        """Skip sending the next n samples (the counter jumps)."""
        with self._lock:
            self._drop_next += n

    def garbage(self, nbytes: int) -> None:
        """Write a burst of nbytes of junk before the next packet."""
        with self._lock:
            self._garbage_next.append(nbytes)

    def pause(self, seconds: float) -> None:
        """Hold transmission for `seconds` of wall time; samples keep being produced and
        are sent in a burst afterwards (a stalled link, nothing lost)."""
        with self._lock:
            self._pause_until = time.monotonic() + seconds
            self._counts = replace(self._counts, pauses=self._counts.pauses + 1)

    def disconnect(self, seconds: float) -> None:
        """Close the link (the reader sees the device disappear) and re-open it after
        `seconds` of wall time; samples produced meanwhile are lost (counted `unsent`)."""
        with self._lock:
            self._disconnect_for = seconds

    # -- the device ---------------------------------------------------------------------

    def _run(self) -> None:
        try:
            assert self.clock is not None
            produced = 0
            last = -math.inf
            while not self._stop.is_set():
                now = time.monotonic()
                self._link_faults(now)
                due = int(self.clock.now() * self.rate)
                if due > produced and now - last >= self.produce_every_s:
                    # At most a lead's worth at once, sent before the next.
                    n = min(due - produced, self._lead)
                    self._produce(n, produced)
                    produced += n
                    last = now
                self._flush(now)
                self._pace(now, due - produced)
                time.sleep(self.tick_s)
        except BaseException as e:  # the test or command shows it; the thread must not vanish
            self.error = e
            raise
        finally:
            if self.clock is not None:
                self.clock.hold(self, False)
                self.clock.caught_up(self, False)

    def _pace(self, now: float, late: int) -> None:
        """Hold the clock while this device is behind: `late` samples due but not yet
        made beyond the lead (the machine too slow for the physics), or a backlog beyond
        the lead that the link will not take, from a link a reader has taken bytes from
        (module docstring)."""
        assert self.clock is not None
        self._seen_reading(now)
        if late > self._lead:
            self.clock.hold(self, True)
            return
        up = self._down_until is None and now >= self._pause_until
        self._carried = min(self._carried, len(self._pending))
        lead_bytes = self._lead * self.codec.packet_size
        behind = up and len(self._pending) > lead_bytes + self._carried
        quiet = now - self._read_at
        if behind and quiet >= self.stale_s:
            # Gone or stalled? Another reader caught up means the station is reading
            # (and this reader is gone until it reads again).
            self._reader_gone = self._reader_gone or self.clock.others_caught_up(self)
            behind = quiet < self.max_stale_s and not self._reader_gone
        self.clock.hold(self, behind)
        self.clock.caught_up(self, up and not self._pending and self.link.unread() == 0)

    def _link_faults(self, now: float) -> None:
        with self._lock:
            seconds, self._disconnect_for = self._disconnect_for, None
        if seconds is not None:
            self.link.close()
            self._lose_pending()
            self._down_until = now + seconds
            self._bump(disconnects=1)
        if self._down_until is not None and now >= self._down_until:
            self._down_until = None
            self.address = self.link.open()
            self._unread_before = self._sent_since = 0

    def _produce(self, n: int, first: int) -> None:
        _, dtheta, dv = self.source.generate(n)
        gyro, accel = self.device.from_increments(dtheta, dv)
        batch = SampleBatch(
            counter=(np.arange(first, first + n) * self.counter_step)
            % self.codec.counter_modulus,
            status=np.full(n, self.codec.all_ok_status),
            gyro=gyro,
            accel=accel,
            temperature=np.full(n, 25.0),
            latency_us=np.full(n, self.latency_us),
        )
        data = self.codec.encode_batch(batch)
        size = self.codec.packet_size
        with self._lock:
            faults = self._drop_next or self._corrupt_next or self._garbage_next
            counts = self._counts
            counts = replace(counts, produced=counts.produced + n)
            if not faults:
                chunk = [(data, n, 0)]
            else:
                chunk = []
                for i in range(n):
                    packet = bytearray(data[i * size : (i + 1) * size])
                    for g in self._garbage_next:
                        chunk.append((self._junk(g), 0, 0))
                        counts = replace(counts, garbage_bytes=counts.garbage_bytes + g,
                                         garbage_bursts=counts.garbage_bursts + 1)
                    self._garbage_next = []
                    if self._drop_next:
                        self._drop_next -= 1
                        counts = replace(counts, dropped=counts.dropped + 1)
                        continue
                    if self._corrupt_next:
                        self._corrupt_next -= 1
                        packet[size // 2] ^= 0x5A
                        chunk.append((bytes(packet), 0, 1))
                        continue
                    chunk.append((bytes(packet), 1, 0))
            self._counts = counts
        for piece, good, bad in chunk:
            self._queue(piece, good, bad)

    def _junk(self, nbytes: int) -> bytes:
        avoid = self.codec.header[0]
        out = bytearray()
        while len(out) < nbytes:
            b = self._rng.randrange(256)
            if b != avoid:
                out.append(b)
        return bytes(out)

    def _queue(self, piece: bytes, good: int, bad: int) -> None:
        if self._down_until is not None or len(self._pending) > self.max_pending_bytes:
            self._bump(unsent=good + bad)
            return
        self._pending += piece
        self._pending_packets.append((len(self._pending), good, bad))

    def _flush(self, now: float) -> None:
        if not self._pending or now < self._pause_until or self._down_until is not None:
            return
        while self._pending:
            taken = self.link.write(memoryview(self._pending))
            if taken is None:  # nobody listening: what was on the wire is gone
                self._lose_pending()
                return
            if taken == 0:
                self._link_full = True
                return
            if self._link_full:
                self._mark_read(now)
                self._link_full = False
            self._sent_since += taken
            self._account_sent(taken)
            del self._pending[:taken]

    def _mark_read(self, now: float) -> None:
        """A reader took bytes now: the first time (or after it was gone) what waits here
        is the backlog it found, not it falling behind."""
        if self._reader_gone or self._read_at == -math.inf:
            self._carried = len(self._pending)
        self._read_at = now
        self._reader_gone = False

    def _seen_reading(self, now: float) -> None:
        """Where the link tells what its reader has not read yet (a pty), a reader that
        keeps up is seen reading too, not only one that drains a full link: less unread
        than was there plus what was written since means it read."""
        unread = self.link.unread()
        if unread is None:
            return
        if unread < self._unread_before + self._sent_since:
            self._mark_read(now)
        self._unread_before, self._sent_since = unread, 0

    def _account_sent(self, taken: int) -> None:
        # Chunks whose last byte went out count as sent.
        done_good = done_bad = 0
        keep: list[tuple[int, int, int]] = []
        for end, good, bad in self._pending_packets:
            if end <= taken:
                done_good += good
                done_bad += bad
            else:
                keep.append((end - taken, good, bad))
        self._pending_packets = keep
        if done_good or done_bad:
            self._bump(sent=done_good, corrupted=done_bad)

    def _lose_pending(self) -> None:
        lost = sum(g + b for _, g, b in self._pending_packets)
        self._pending.clear()
        self._pending_packets = []
        if lost:
            self._bump(unsent=lost)

    def _bump(self, **delta: int) -> None:
        with self._lock:
            c = self._counts
            self._counts = replace(c, **{k: getattr(c, k) + v for k, v in delta.items()})

