"""The runner's IMU data path: consume the stream, keep recent samples, record captures.

A `Recorder` reads every block of an `ImuStream` in a background task. It keeps the last
minutes in memory (for stillness checks and for a capture that starts a little in the
past, e.g. a shared window) and feeds the active `Capture`s, one per sequence attempt
being recorded. A capture writes its samples to raw_chunks as they arrive, about one
second (`chunk_samples`) per row and transaction, and splits chunks at gaps so that each
chunk is contiguous on the sample clock. The chunks go to the database's writer thread
(station.runner.storage): while another process locks the database or its disk is full
they wait in memory, up to `buffer_samples`; beyond that the run must stop
(`StorageOverflow`, naming the database, or the disk and its free space) rather than lose
data. Waits are counted in samples (`wait_for_index`); only
silence of the IMU is judged on the wall clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import sqlite3
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from station.imu.settings import ImuSettings
from station.imu.stream import ImuBlock, ImuStream
from station.runner.storage import RunStore, StorageFailed
from station.store import disk
from station.store import raw as raw_store
from station.store.writer import is_disk_full


class ImuLost(Exception):
    """The IMU stopped sending (or the stream ended)."""


class StorageOverflow(StorageFailed):
    """Raw data waiting for a locked database or a full disk would no longer fit in memory."""


@dataclass(frozen=True)
class RawChunk:
    """Consecutive samples of one attempt, ready for `station.store.raw.add_chunk`."""

    run_id: int
    phase: str
    seq_key: str
    attempt: int
    first_sample_index: int
    t: np.ndarray
    dtheta: np.ndarray
    dv: np.ndarray
    counter: np.ndarray
    status: np.ndarray
    packets: bytes | None
    imu: ImuSettings | None  # the settings that decode `packets`
    missing: int
    crc_errors: int

    @property
    def n(self) -> int:
        return len(self.t)

    def write(self, conn: sqlite3.Connection) -> int:
        return raw_store.add_chunk(conn, **{k: getattr(self, k)
                                            for k in self.__dataclass_fields__})


ChunkSink = Callable[[RawChunk], None]


@dataclass
class Gap:
    index: int  # first index after the gap
    missing: int
    crc_errors: int
    reconnected: bool


@dataclass
class Capture:
    """The samples of one sequence attempt from `start_index` on, in memory and in SQLite."""

    run_id: int
    phase: str
    seq_key: str
    attempt: int
    start_index: int
    chunk_samples: int
    imu: ImuSettings | None = None  # the settings that decode the packets
    end_index: int | None = None  # exclusive; None while recording
    blocks: list[ImuBlock] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)
    bad_status: int = 0
    _pending: list[ImuBlock] = field(default_factory=list)
    _pending_n: int = 0
    _pending_missing: int = 0
    _pending_crc: int = 0
    _next_index: int | None = None

    def add(self, block: ImuBlock, sink: ChunkSink) -> None:
        lo = self.start_index
        hi = self.end_index if self.end_index is not None else None
        if block.end_index <= lo or (hi is not None and block.first_index >= hi):
            return
        i0 = max(0, lo - block.first_index)
        i1 = block.n if hi is None else min(block.n, hi - block.first_index)
        part = _slice(block, i0, i1)
        expected = self._next_index if self._next_index is not None else self.start_index
        if part.first_index != expected:
            missing = part.first_index - expected
            self.gaps.append(Gap(part.first_index, missing, block.crc_errors_before,
                                 block.reconnected_before))
            self.flush(sink)
            self._pending_missing += max(missing, 0)
            self._pending_crc += block.crc_errors_before
        elif self._next_index is not None and (block.crc_errors_before or
                                               block.reconnected_before) and i0 == 0:
            self.gaps.append(Gap(part.first_index, 0, block.crc_errors_before,
                                 block.reconnected_before))
        self._next_index = part.end_index
        self.bad_status += int(np.count_nonzero(~part.status_ok))
        self.blocks.append(part)
        self._pending.append(part)
        self._pending_n += part.n
        if self._pending_n >= self.chunk_samples:
            self.flush(sink)

    def flush(self, sink: ChunkSink) -> None:
        """Hand the pending samples to `sink` as one raw chunk (one row, one transaction)."""
        if not self._pending:
            return
        parts = self._pending
        sink(RawChunk(
            run_id=self.run_id, phase=self.phase, seq_key=self.seq_key,
            attempt=self.attempt, first_sample_index=parts[0].first_index,
            t=np.concatenate([p.t for p in parts]),
            dtheta=np.concatenate([p.dtheta for p in parts]),
            dv=np.concatenate([p.dv for p in parts]),
            counter=np.concatenate([p.counter for p in parts]),
            status=np.concatenate([p.status for p in parts]),
            packets=b"".join(p.raw for p in parts) or None, imu=self.imu,
            missing=self._pending_missing, crc_errors=self._pending_crc,
        ))
        self._pending = []
        self._pending_n = self._pending_missing = self._pending_crc = 0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """index (N,), t (N,), dtheta (N, 3), dv (N, 3) of everything captured."""
        if not self.blocks:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        idx = np.concatenate([b.first_index + np.arange(b.n) for b in self.blocks])
        return (idx, np.concatenate([b.t for b in self.blocks]),
                np.concatenate([b.dtheta for b in self.blocks]),
                np.concatenate([b.dv for b in self.blocks]))


def _slice(b: ImuBlock, i0: int, i1: int) -> ImuBlock:
    if i0 == 0 and i1 == b.n:
        return b
    size = len(b.raw) // b.n if b.n else 0
    return ImuBlock(
        first_index=b.first_index + i0, t=b.t[i0:i1], dtheta=b.dtheta[i0:i1],
        dv=b.dv[i0:i1], counter=b.counter[i0:i1], status=b.status[i0:i1],
        status_ok=b.status_ok[i0:i1], temperature=b.temperature[i0:i1],
        raw=b.raw[i0 * size:i1 * size],
        missing_before=b.missing_before if i0 == 0 else 0,
        crc_errors_before=b.crc_errors_before if i0 == 0 else 0,
        reconnected_before=b.reconnected_before if i0 == 0 else False,
    )


class Recorder:
    """Consumes an ImuStream for one run; see the module docstring.

    silence_s: wall seconds without a block after which waits raise ImuLost.
    buffer_samples: raw samples that may wait in memory for the database (default: as
    many as the ring keeps).
    """

    def __init__(self, store: RunStore, run_id: int, stream: ImuStream, *,
                 chunk_samples: int, keep_samples: int, silence_s: float = 3.0,
                 buffer_samples: int | None = None, sample_rate_hz: float = 0.0,
                 on_block: Callable[[ImuBlock], None] | None = None) -> None:
        self.store = store
        self.run_id = run_id
        self.stream = stream
        self.chunk_samples = max(1, int(chunk_samples))
        self.keep_samples = int(keep_samples)
        self.buffer_samples = int(buffer_samples if buffer_samples is not None
                                  else keep_samples)
        self.sample_rate_hz = sample_rate_hz
        self.silence_s = silence_s
        self.on_block = on_block
        self.ring: deque[ImuBlock] = deque()
        self._ring_n = 0
        self.end_index = -1  # one past the newest sample; -1 before any
        self.captures: list[Capture] = []
        #: Samples handed to the database so far (committed, or waiting in memory).
        self.samples_stored = 0
        self.missing_total = 0
        self.crc_total = 0
        self._new = asyncio.Event()
        self._task: asyncio.Task | None = None
        self._error: BaseException | None = None
        self._last_block_wall = time.monotonic()
        self._ended = False
        self._samples_while_waiting = 0

    async def start(self) -> None:
        sub = self.stream.blocks()
        self._task = asyncio.create_task(self._consume(sub), name=f"recorder run {self.run_id}")

    async def stop(self) -> None:
        """Stop reading; hand what the captures hold to the database and wait for it."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        for c in self.captures:
            c.flush(self._store_chunk)
        await self.store.drain()

    def _store_chunk(self, chunk: RawChunk) -> None:
        """The captures' sink: queue the chunk for the writer thread; stop the run if
        the chunks waiting for a locked database would overflow the buffer."""
        self.store.write_later(chunk.write, samples=chunk.n)
        self.samples_stored += chunk.n
        self._check_buffer()

    @property
    def samples_waiting(self) -> int:
        """IMU samples held in memory for the database: queued raw chunks, or the samples
        that arrived while a write has been waiting, whichever is more."""
        return max(self.store.buffered_samples, self._samples_while_waiting)

    def _check_buffer(self) -> None:
        """Stop the run (the store abandons its writes) once the raw data waiting for the
        database, or the IMU data that arrived while a write has been waiting (the runner
        may be held by it, with no capture going), exceed the buffer."""
        waiting = self.samples_waiting
        if waiting > self.buffer_samples and self.store.error is None:
            self.store.abandon(StorageOverflow(self._overflow(waiting)))
            self._new.set()

    def _overflow(self, waiting: int) -> str:
        rate = self.sample_rate_hz or 1.0
        path = self.store.path
        held = (f"{waiting} IMU samples ({waiting / rate:.0f} s) are waiting in memory, more "
                f"than the {self.buffer_samples} it holds")
        cause = self.store.stall_error
        if cause is not None and is_disk_full(cause):
            return (f"the database {path} cannot store raw data: {disk.describe(path)}, and "
                    f"the disk is full ({cause}); {held}. Free space on that disk, then "
                    "resume the run (`srt-station calibrate --resume`): the sequences "
                    "stored complete are kept")
        return (f"the database {path} has not accepted raw data for too long: {held}; "
                "another program keeps the database locked: close it, then resume the run "
                "(`srt-station calibrate --resume`): the sequences stored complete are kept")

    async def _consume(self, sub: object) -> None:
        try:
            async with sub as blocks:  # type: ignore[attr-defined]
                async for block in blocks:
                    self._on(block)
        except asyncio.CancelledError:
            raise
        except BaseException as e:  # kept and raised to the waiting runner
            self._error = e
        finally:
            self._ended = True
            self._new.set()

    def _on(self, block: ImuBlock) -> None:
        self._last_block_wall = time.monotonic()
        self.missing_total += block.missing_before
        self.crc_total += block.crc_errors_before
        self.ring.append(block)
        self._ring_n += block.n
        while self.ring and self._ring_n - self.ring[0].n >= self.keep_samples:
            self._ring_n -= self.ring.popleft().n
        self.end_index = block.end_index
        for c in self.captures:
            c.add(block, self._store_chunk)
        if self.store.stall_error is not None:
            self._samples_while_waiting += block.n
            self._check_buffer()
        else:
            self._samples_while_waiting = 0
        if self.on_block is not None:
            self.on_block(block)
        self._new.set()

    # -- waits ----------------------------------------------------------------------

    async def wait_for_index(self, k: int) -> None:
        """Until sample k - 1 has arrived (end_index >= k). Raises ImuLost on silence."""
        while self.end_index < k:
            if self.store.error is not None:
                raise self.store.error
            if self._error is not None:
                raise ImuLost(f"IMU stream failed: {self._error}")
            if self._ended:
                raise ImuLost("IMU stream ended")
            self._new.clear()
            remaining = self.silence_s - (time.monotonic() - self._last_block_wall)
            if remaining <= 0:
                raise ImuLost(
                    f"no IMU data for {self.silence_s:g} s: check the IMU cable and power"
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._new.wait(), remaining)

    async def wait_first(self) -> int:
        await self.wait_for_index(1)
        return self.end_index

    def recent(self, i0: int, i1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """t, dtheta, dv of samples [i0, i1) from memory, and the number missing in it."""
        ts, gs, vs = [], [], []
        have = 0
        # Newest first: callers look at the last second or so of a long ring.
        for b in reversed(self.ring):
            if b.end_index <= i0:
                break
            if b.first_index >= i1:
                continue
            a, z = max(0, i0 - b.first_index), min(b.n, i1 - b.first_index)
            ts.append(b.t[a:z])
            gs.append(b.dtheta[a:z])
            vs.append(b.dv[a:z])
            have += z - a
        ts.reverse()
        gs.reverse()
        vs.reverse()
        if not ts:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), i1 - i0
        return np.concatenate(ts), np.concatenate(gs), np.concatenate(vs), (i1 - i0) - have

    # -- captures -------------------------------------------------------------------

    def begin(self, phase: str, seq_key: str, attempt: int, start_index: int) -> Capture:
        """Start recording from `start_index` (backfilled from memory if already past)."""
        c = Capture(self.run_id, phase, seq_key, attempt, start_index, self.chunk_samples,
                    imu=self.stream.settings)
        oldest = self.ring[0].first_index if self.ring else self.end_index
        if self.ring and start_index < oldest:
            raise ImuLost(f"samples from {start_index} are no longer in memory (oldest "
                          f"{oldest}): the station fell behind the IMU")
        for b in self.ring:
            c.add(b, self._store_chunk)
        self.captures.append(c)
        return c

    def end(self, c: Capture, end_index: int) -> None:
        """Stop at `end_index` (exclusive; data must have arrived) and flush."""
        c.end_index = end_index
        c.blocks = [_slice(b, 0, min(b.n, end_index - b.first_index)) for b in c.blocks
                    if b.first_index < end_index]
        # Pending samples past the end are not part of this attempt.
        c._pending = [_slice(b, 0, min(b.n, end_index - b.first_index)) for b in c._pending
                      if b.first_index < end_index]
        c.flush(self._store_chunk)
        if c in self.captures:
            self.captures.remove(c)

    def discard(self, c: Capture) -> None:
        """Stop a capture early (aborted attempt): what was recorded is kept."""
        c.flush(self._store_chunk)
        if c in self.captures:
            self.captures.remove(c)
