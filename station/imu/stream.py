"""The interface the runner uses to receive IMU data: `ImuStream`, `ImuBlock`, `ImuStats`.

Usage (the runner)::

    stream = SerialImuReader(settings)          # station.imu.reader, or any ImuStream
    await stream.start()                        # returns at once; connects in the background
    async with stream.blocks() as blocks:       # subscribe first, then consume
        async for block in blocks:
            ...                                 # block.t, block.dtheta, block.dv, block.raw
    await stream.stop()                         # ends every subscription's iteration

Sample clock: every sample has an index on the IMU's own clock. The first sample after
`start()` has index 0; each later sample's index is the previous one plus one plus the
number of samples the sequence counter says are missing in between. The time of sample
k is `t = (k + 1) / sample_rate_hz` seconds: the time at the *end* of its increment
(increment k covers (k/rate, (k+1)/rate]), as in the recording format (docs/formats.md section 1).
Host time is never used for sample times, so a simulator running faster than real time
gives the same data as real time.

Blocks are contiguous: inside one block the indices are `first_index + arange(n)`.
Every gap starts a new block, and the block after a gap says what was lost just before
it (`missing_before`, `crc_errors_before`, `reconnected_before`). A window of samples
[i0, i1) is clean exactly when no block starting inside (i0, i1) has `missing_before > 0`
and every status in it is ok (`status_ok`).

Across a reconnect the counter (modulo 128 for the KVH) cannot tell how many samples
were lost; the reader then estimates the gap from the host time of the outage and the
rate observed before it, consistent with the counter, and sets `reconnected_before`.
Indices after a reconnect are therefore an estimate: treat such a gap as a broken window.
"""

from __future__ import annotations

import asyncio
import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from station.imu.settings import ImuSettings


@dataclass(frozen=True)
class ImuBlock:
    """Consecutive decoded IMU samples, converted to SI increments.

    Attributes
    ----------
    first_index : int
        Sample-clock index of the first sample; sample i of the block has index
        `first_index + i`.
    t : ndarray, shape (n,), float64
        Seconds on the IMU sample clock, time at the end of each increment.
    dtheta : ndarray, shape (n, 3), float64
        Gyro angle increments, rad, IMU axes x, y, z.
    dv : ndarray, shape (n, 3), float64
        Accelerometer velocity increments, m/s, IMU axes x, y, z.
    counter : ndarray, shape (n,), int64
        The device's sequence counter of each packet, as received.
    status : ndarray, shape (n,), int64
        The device's status word of each packet, as received (codec-specific).
    status_ok : ndarray, shape (n,), bool
        The codec's verdict on `status` (every sensor reports valid).
    temperature : ndarray, shape (n,), float64
        Device temperature, degC (NaN when the codec carries none).
    raw : bytes
        The n packets exactly as received (n * packet_size bytes), so data can be stored
        as received and re-decoded later.
    missing_before : int
        Samples missing between the previous block and this one (dropped on the link or
        lost to a CRC error). 0 for a block that continues the previous one.
    crc_errors_before : int
        Packets rejected by their CRC since the previous block.
    reconnected_before : bool
        The link was lost and re-opened since the previous block; `missing_before` is then
        an estimate (see module docstring).
    """

    first_index: int
    t: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    counter: np.ndarray
    status: np.ndarray
    status_ok: np.ndarray
    temperature: np.ndarray
    raw: bytes
    missing_before: int = 0
    crc_errors_before: int = 0
    reconnected_before: bool = False

    @property
    def n(self) -> int:
        """Number of samples in the block."""
        return len(self.t)

    @property
    def end_index(self) -> int:
        """Index one past the last sample of the block."""
        return self.first_index + len(self.t)


@dataclass(frozen=True)
class ImuStats:
    """Running health of an IMU link; a snapshot, taken by `ImuStream.stats`.

    packets: valid packets received. crc_errors: packets rejected by their CRC.
    missing: samples missing by the sequence counter (dropped or corrupted; estimated
    across reconnects). bad_status: samples whose status says a sensor is not valid.
    resyncs: times the reader lost packet alignment and found it
    again. garbage_bytes: bytes discarded that were not part of a valid packet (includes
    the bytes of corrupted packets). false_headers: header patterns found while searching
    that failed their CRC and were not at a packet boundary. rate_hz: valid packets per
    second of host time over the last `window_s`. reconnects: successful re-opens after a
    lost link. connected: the link is open now. last_error: the last problem, for people
    (None if there was none). last_index: index of the newest sample (-1 before any).
    seconds_since_data: host seconds since the last valid packet (None before any).
    stale_bytes: bytes discarded at opens as buffered before the port was opened (the
    last open's in `stale_bytes_last`; station.imu.reader). settling: the reader is still
    discarding such bytes after an open. config_error: the data contradict the IMU
    settings (station.imu.startcheck); nothing is published then. config_warning: the
    same contradiction for a reader that publishes anyway (`imu monitor`). latency_us: the last
    datagram's own latency field (STIM300), None for codecs without one.
    """

    packets: int = 0
    crc_errors: int = 0
    missing: int = 0
    bad_status: int = 0
    resyncs: int = 0
    garbage_bytes: int = 0
    false_headers: int = 0
    bytes_received: int = 0
    rate_hz: float = 0.0
    window_s: float = 1.0
    reconnects: int = 0
    disconnects: int = 0
    connected: bool = False
    last_error: str | None = None
    last_index: int = -1
    seconds_since_data: float | None = None
    stale_bytes: int = 0
    stale_bytes_last: int = 0
    settling: bool = False
    config_error: str | None = None
    config_warning: str | None = None
    latency_us: float | None = None

    def as_dict(self) -> dict[str, object]:
        return dataclasses.asdict(self)


def sample_time(index: np.ndarray, sample_rate_hz: float) -> np.ndarray:
    """Seconds on the sample clock at the end of increment `index` (see the docstring)."""
    return (np.asarray(index, dtype=np.int64) + 1) / sample_rate_hz


_END = object()


class ImuConfigError(Exception):
    """The IMU's data contradict its settings (station.imu.startcheck): nothing was
    published, and every subscription ends with this error. `str(e)` names the setting."""


class BlockSubscription:
    """One subscriber's queue of blocks, from the moment it was created.

    Iterate with `async for`; the iteration ends when the stream stops. Use as an
    (async) context manager, or call `close()`, to unsubscribe. The queue is unbounded
    so that no sample is ever dropped for a slow consumer: keep consuming.
    """

    def __init__(self, stream: ImuStream) -> None:
        self._stream = stream
        self._queue: asyncio.Queue[object] = asyncio.Queue()
        self.closed = False

    def _put(self, item: object) -> None:
        self._queue.put_nowait(item)

    def __aiter__(self) -> BlockSubscription:
        return self

    async def __anext__(self) -> ImuBlock:
        if self.closed and self._queue.empty():
            raise StopAsyncIteration
        item = await self._queue.get()
        if item is _END:
            self.closed = True
            raise StopAsyncIteration
        if isinstance(item, BaseException):
            self.closed = True
            raise item
        assert isinstance(item, ImuBlock)
        return item

    async def get(self, timeout: float | None = None) -> ImuBlock | None:
        """The next block, or None when the stream has stopped; raises TimeoutError."""
        try:
            return await asyncio.wait_for(self.__anext__(), timeout)
        except StopAsyncIteration:
            return None

    def pending(self) -> int:
        """Blocks queued and not yet consumed."""
        return self._queue.qsize()

    def close(self) -> None:
        self._stream._unsubscribe(self)
        self.closed = True

    async def __aenter__(self) -> BlockSubscription:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


class ImuStream(ABC):
    """A source of decoded IMU samples: the station's whole view of an IMU.

    Implementations: `station.imu.reader.SerialImuReader` (a real serial port, a pty, or a
    `socket://` URL). Subclasses call `_publish(block)` for each new block and `_finish()`
    when they stop.
    """

    sample_rate_hz: float
    #: The IMU's settings: they decode the packets again (station.imu.packets).
    settings: ImuSettings

    def __init__(self) -> None:
        self._subscribers: list[BlockSubscription] = []
        self._failure: BaseException | None = None

    @abstractmethod
    async def start(self) -> None:
        """Begin receiving; returns at once (the link is opened, and re-opened, in the
        background; see `stats.connected` and `stats.last_error`)."""

    @abstractmethod
    async def stop(self) -> None:
        """Close the link and end every subscription. Blocks already published stay
        queued for their subscribers."""

    @property
    @abstractmethod
    def stats(self) -> ImuStats:
        """A snapshot of the link's running statistics."""

    def blocks(self) -> BlockSubscription:
        """Subscribe: every block published from now on is queued for this subscriber.
        On a stream that failed (`ImuConfigError`) the subscription raises that at once."""
        sub = BlockSubscription(self)
        if self._failure is not None:
            sub._put(self._failure)
            return sub
        self._subscribers.append(sub)
        return sub

    def _unsubscribe(self, sub: BlockSubscription) -> None:
        if sub in self._subscribers:
            self._subscribers.remove(sub)

    def _publish(self, block: ImuBlock) -> None:
        for sub in self._subscribers:
            sub._put(block)

    def _finish(self) -> None:
        for sub in self._subscribers:
            sub._put(_END)
        self._subscribers.clear()

    def _fail(self, error: BaseException) -> None:
        """End every subscription, present and future, with `error`."""
        self._failure = error
        for sub in self._subscribers:
            sub._put(error)
        self._subscribers.clear()
