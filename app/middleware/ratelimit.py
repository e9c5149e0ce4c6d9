"""Login limits that hold under concurrency, in bounded memory.

`LoginLimiter` counts failed logins per user name and per client address in a sliding
window. A login *reserves* a slot before its password is checked, and the slot counts
as a failure until the check succeeds: twelve concurrent wrong passwords for one name get
five checks and seven refusals, not twelve checks. Its memory is bounded: keys expire
with the window and the least recently used are dropped beyond `max_keys`.

`PasswordGate` runs the password checks (argon2id, 64 MiB and a few hundred ms of CPU
each) in worker threads, at most one per core at a time, and refuses at once when too
many are already waiting, so a burst of logins costs neither the event loop nor memory.

In memory on purpose: a restart forgets the counts, and no database write is made for
a refused attempt.
"""

from __future__ import annotations

import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from typing import TypeVar

import anyio.to_thread

T = TypeVar("T")


class TooManyFailures(Exception):
    def __init__(self, retry_after_s: float) -> None:
        super().__init__(f"retry after {retry_after_s:.0f} s")
        self.retry_after_s = retry_after_s


class GateBusy(Exception):
    """Too many password checks are running or waiting."""


class _Slot:
    """One attempt in a key's window: pending until its check ends, then a failure
    (kept) or a success (removed)."""

    __slots__ = ("pending", "ts")

    def __init__(self, ts: float) -> None:
        self.ts = ts
        self.pending = True


class LoginAttempt:
    """The slots one login holds; end it with `failed()` or `succeeded()`."""

    def __init__(self, limiter: LoginLimiter, slots: dict[tuple[str, str], _Slot]) -> None:
        self._limiter = limiter
        self._slots = slots

    def failed(self) -> None:
        with self._limiter._lock:
            for slot in self._slots.values():
                slot.pending = False

    def succeeded(self, *, forgive: tuple[str, ...] = ("user",)) -> None:
        """Release the slots; the earlier failures of the `forgive` kinds are forgotten
        too (the user name's, not the address's: one success from an address must not
        reset what a guesser did from it)."""
        self._limiter._release(self._slots, forgive)


class LoginLimiter:
    """`limits`: the most failures per key of each kind in `window_s`, e.g.
    `{"user": 5, "ip": 20}`; `begin(user=name, ip=address)` reserves one slot of each."""

    def __init__(
        self,
        limits: Mapping[str, int],
        window_s: float,
        *,
        max_keys: int = 10_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if any(n < 1 for n in limits.values()):
            raise ValueError(f"login limits must be at least 1, got {dict(limits)}")
        self.limits = dict(limits)
        self.window_s = window_s
        self.max_keys = max_keys
        self._clock = clock
        # Least recently used first; each deque holds at most `limits[kind]` slots, since a
        # key that holds that many refuses new attempts.
        self._keys: OrderedDict[tuple[str, str], deque[_Slot]] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._keys)

    def _trim(self, q: deque[_Slot], now: float) -> None:
        horizon = now - self.window_s
        while q and q[0].ts <= horizon and not q[0].pending:
            q.popleft()

    def _expire(self, now: float) -> None:
        """Drop the keys whose every slot has left the window, oldest first."""
        while self._keys:
            key, q = next(iter(self._keys.items()))
            self._trim(q, now)
            if q:
                # Keys are in order of their newest slot: the rest are younger.
                return
            del self._keys[key]

    def retry_after(self, **keys: str) -> float:
        """Seconds until an attempt with these keys would be allowed; 0: allowed now."""
        now = self._clock()
        with self._lock:
            self._expire(now)
            return self._wait(keys, now)

    def _wait(self, keys: Mapping[str, str], now: float) -> float:
        wait = 0.0
        for kind, value in keys.items():
            q = self._keys.get((kind, value))
            if q is not None:
                self._trim(q, now)
            if q is not None and len(q) >= self.limits[kind]:
                wait = max(wait, q[0].ts + self.window_s - now, 1.0)
        return wait

    def begin(self, **keys: str) -> LoginAttempt:
        """Reserve a slot under every key, or raise `TooManyFailures`."""
        unknown = set(keys) - set(self.limits)
        if unknown:
            raise ValueError(f"no login limit for {sorted(unknown)}")
        now = self._clock()
        with self._lock:
            self._expire(now)
            wait = self._wait(keys, now)
            if wait > 0:
                raise TooManyFailures(wait)
            slots = {}
            for kind, value in keys.items():
                key = (kind, value)
                q = self._keys.get(key)
                if q is None:
                    q = self._keys[key] = deque()
                q.append(slot := _Slot(now))
                self._keys.move_to_end(key)
                slots[key] = slot
            while len(self._keys) > self.max_keys:
                self._keys.popitem(last=False)
        return LoginAttempt(self, slots)

    def _release(self, slots: dict[tuple[str, str], _Slot], forgive: tuple[str, ...]) -> None:
        with self._lock:
            for key, slot in slots.items():
                q = self._keys.get(key)
                if q is None:
                    continue
                if key[0] in forgive:
                    kept = [s for s in q if s.pending and s is not slot]
                    q.clear()
                    q.extend(kept)
                elif slot in q:
                    q.remove(slot)
                if not q:
                    del self._keys[key]


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class PasswordGate:
    """Runs password checks in worker threads, `slots` at a time; with `slots` running
    and `max_waiting` waiting, a new check raises `GateBusy` at once."""

    def __init__(self, slots: int | None = None, max_waiting: int | None = None) -> None:
        self.slots = slots or cores()
        self.max_waiting = self.slots * 4 if max_waiting is None else max_waiting
        self._semaphore = threading.BoundedSemaphore(self.slots)
        self._lock = threading.Lock()
        self._queued = 0  # running and waiting
        self._running = 0
        self.peak_running = 0  # the most checks that ever ran at once (for tests)

    async def run(self, check: Callable[[], T]) -> T:
        with self._lock:
            if self._queued >= self.slots + self.max_waiting:
                raise GateBusy
            self._queued += 1
        try:
            return await anyio.to_thread.run_sync(self._run, check)
        finally:
            with self._lock:
                self._queued -= 1

    def _run(self, check: Callable[[], T]) -> T:
        with self._semaphore:
            with self._lock:
                self._running += 1
                self.peak_running = max(self.peak_running, self._running)
            try:
                return check()
            finally:
                with self._lock:
                    self._running -= 1
