"""Store-and-forward delivery of finished runs to the MES or the fleet: an asyncio task.

Each pending outbox row is POSTed as JSON to the configured MES URL with the header
`Idempotency-Key` set to the row's key, so the MES can drop a result it already has (after
a response was lost to a timeout, or the station restarted between the MES's answer and
the row being marked). All state lives in the outbox table, so a restarted station
continues where it stopped.

Outcome of one attempt:

- 2xx: delivered.
- 408, 429, 5xx, timeout, connection failure: retried after an exponential back-off with
  jitter, capped (`Retry-After` is honoured up to the cap). The rest of the batch waits
  for the next pass, so a down MES is not hammered.
- any other status (4xx, 3xx): failed, with the reason stored for the admin page; a
  failed row is sent again only when an admin requeues it.

One pusher delivers the rows of one outbox destination. The MES's request is the row's
JSON payload; another destination brings its own `request_for(row)` (the fleet's push
also carries the run's recording, station.mes.fleet) and may widen the statuses retried.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import httpx

from station.store import Database
from station.store import outbox as store
from station.store.timestamps import parse_utc, utc_text

log = logging.getLogger(__name__)

_RETRY_STATUSES = frozenset({408, 429})
_END_OF_TIME = "9999-12-31T23:59:59.999Z"  # sorts after every due time


@dataclass(frozen=True)
class PushSettings:
    """url: the MES endpoint receiving POSTs. Times in seconds.

    timeout_s bounds each request (connect, send, wait, read); backoff_base_s is the delay
    after the first failure, doubled per attempt up to backoff_max_s; idle_poll_s is how
    often the outbox is looked at when nothing is due (rows can come from another process).
    """

    url: str
    timeout_s: float = 10.0
    backoff_base_s: float = 2.0
    backoff_max_s: float = 600.0
    idle_poll_s: float = 5.0
    batch: int = 20
    headers: Mapping[str, str] = field(default_factory=dict)
    destination: str = "mes"  # the outbox rows this pusher delivers
    peer: str = "MES"  # how messages name the receiver
    retry_statuses: frozenset[int] = _RETRY_STATUSES  # besides 5xx

    def __post_init__(self) -> None:
        if not self.url.startswith(("http://", "https://")):
            raise ValueError(f"{self.peer} URL must start with http:// or https://, "
                             f"got {self.url!r}")
        for name in ("timeout_s", "backoff_base_s", "backoff_max_s", "idle_poll_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.backoff_max_s < self.backoff_base_s:
            raise ValueError("backoff_max_s must be at least backoff_base_s")


def backoff_delay(attempts: int, base_s: float, cap_s: float, rng: random.Random) -> float:
    """Delay before the next try after `attempts` failures (>= 1): exponential, capped,
    with "equal jitter" (half fixed, half random) so stations that failed together do not
    retry together yet never retry sooner than half the nominal delay."""
    nominal = min(cap_s, base_s * 2.0 ** min(max(attempts, 1) - 1, 60))
    return nominal / 2.0 + rng.uniform(0.0, nominal / 2.0)


def _stamp(delay_s: float) -> str:
    return utc_text(datetime.now(UTC) + timedelta(seconds=delay_s))


def _seconds_until(stamp: str) -> float:
    return (parse_utc(stamp) - datetime.now(UTC)).total_seconds()


def _retry_after(resp: httpx.Response) -> float | None:
    value = resp.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        return None  # an HTTP date: use our own back-off


class UndeliverableRow(Exception):
    """Raised by a `request_for` when a row cannot become a request (its stored data are
    damaged): the row is failed with this message, for an admin to look at."""


@dataclass(frozen=True)
class OutgoingRequest:
    """One POST of a row: JSON `content`, or multipart `files` (httpx's form)."""

    url: str
    headers: Mapping[str, str] = field(default_factory=dict)
    content: bytes | None = None
    files: Mapping[str, tuple[str, bytes, str]] | None = None
    data: Mapping[str, str] | None = None


@dataclass(frozen=True)
class Attempt:
    """What happened to one row: 'delivered', 'retry' or 'failed', and why."""

    row_id: int
    result: str
    detail: str


class OutboxPusher:
    """Delivers the outbox of `db` to `settings.url`. `start()` runs it as a task;
    `wake()` after a run finished makes it look at once; `stop()` ends it.

    request_for(row) builds a row's request (in a worker thread: it may read the
    database); by default the row's JSON payload to `settings.url`. before_pass() runs (in a
    thread) before each pass over the due rows, e.g. to queue rows for new runs.
    """

    def __init__(
        self,
        db: Database,
        settings: PushSettings,
        *,
        rng: random.Random | None = None,
        request_for: Callable[[store.OutboxRow], OutgoingRequest] | None = None,
        before_pass: Callable[[], object] | None = None,
    ) -> None:
        self.db = db
        self.settings = settings
        self.rng = rng or random.Random()
        self.request_for = request_for or self._json_request
        self.before_pass = before_pass
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._client: httpx.AsyncClient | None = None

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> asyncio.Task[None]:
        if self._task is not None and not self._task.done():
            raise RuntimeError("the outbox pusher is already running")
        self._task = asyncio.create_task(self.run(),
                                         name=f"{self.settings.destination}-outbox-push")
        return self._task

    def wake(self) -> None:
        self._wake.set()

    async def stop(self) -> None:
        if self._task is None:
            return
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self._task = None

    async def run(self) -> None:
        """Deliver forever (until cancelled). Never raises for MES or network trouble."""
        timeout = httpx.Timeout(self.settings.timeout_s)
        async with httpx.AsyncClient(
            timeout=timeout, follow_redirects=False
        ) as client:
            self._client = client
            try:
                while True:
                    try:
                        attempts = await self.deliver_due()
                    except Exception:
                        # A database problem must not end delivery for good: log it, wait,
                        # look again. Rows stay pending, so nothing is lost.
                        log.exception("outbox delivery pass failed; retrying")
                        attempts = []
                    if attempts and all(a.result == "delivered" for a in attempts):
                        continue  # maybe more due rows
                    await self._sleep()
            finally:
                self._client = None

    async def _sleep(self) -> None:
        nxt = await asyncio.to_thread(store.next_attempt_at, self.db, self.settings.destination)
        delay = self.settings.idle_poll_s
        if nxt is not None:
            delay = min(delay, max(0.0, _seconds_until(nxt)))
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._wake.wait(), timeout=delay + 0.001)
        self._wake.clear()

    # -- delivery ---------------------------------------------------------------------

    async def deliver_due(self, now: str | None = None) -> list[Attempt]:
        """One pass over the rows due at `now` (default: now); stops at the first temporary
        failure."""
        if self.before_pass is not None:
            await asyncio.to_thread(self.before_pass)
        rows = await asyncio.to_thread(store.due, self.db, now, self.settings.batch,
                                       self.settings.destination)
        done: list[Attempt] = []
        for row in rows:
            attempt = await self.deliver(row)
            done.append(attempt)
            if attempt.result == "retry":
                break
        return done

    async def drain(self, on_attempt: Callable[[store.OutboxRow, Attempt], object] | None = None
                    ) -> list[Attempt]:
        """Deliver every pending row now, back-off or not (`srt-station push`: once, for cron
        and tests), oldest first; stops at the first temporary failure."""
        async with httpx.AsyncClient(timeout=httpx.Timeout(self.settings.timeout_s),
                                     follow_redirects=False) as client:
            self._client = client
            try:
                if self.before_pass is not None:
                    await asyncio.to_thread(self.before_pass)
                done: list[Attempt] = []
                while rows := await asyncio.to_thread(
                        store.due, self.db, _END_OF_TIME, self.settings.batch,
                        self.settings.destination):
                    for row in rows:
                        attempt = await self.deliver(row)
                        done.append(attempt)
                        if on_attempt is not None:
                            on_attempt(row, attempt)
                        if attempt.result == "retry":
                            return done
                return done
            finally:
                self._client = None

    def _json_request(self, row: store.OutboxRow) -> OutgoingRequest:
        return OutgoingRequest(self.settings.url, {"Content-Type": "application/json"},
                               content=row.payload.encode("utf-8"))

    async def _post(self, row: store.OutboxRow) -> httpx.Response:
        req = await asyncio.to_thread(self.request_for, row)
        headers = {**self.settings.headers, **req.headers,
                   "Idempotency-Key": row.idempotency_key}
        kw = {"content": req.content, "files": req.files, "data": req.data,
              "headers": headers}
        if self._client is not None:
            return await self._client.post(req.url, **kw)
        async with httpx.AsyncClient(timeout=httpx.Timeout(self.settings.timeout_s)) as client:
            return await client.post(req.url, **kw)

    async def deliver(self, row: store.OutboxRow) -> Attempt:
        """One attempt at one row; its outcome is recorded in the outbox."""
        s = self.settings
        retry_after: float | None = None
        try:
            resp = await self._post(row)
        except UndeliverableRow as e:
            reason = f"cannot send this result to the {s.peer}: {e}"
            await asyncio.to_thread(store.mark_failed, self.db, row.id, reason)
            log.warning("outbox row %s failed for good: %s", row.id, reason)
            return Attempt(row.id, "failed", reason)
        except httpx.TimeoutException:
            problem = f"no answer from the {s.peer} within {s.timeout_s:g} s"
        except httpx.TransportError as e:
            problem = f"cannot reach the {s.peer} at {s.url}: {e or type(e).__name__}"
        else:
            code = resp.status_code
            if 200 <= code < 300:
                await asyncio.to_thread(store.mark_delivered, self.db, row.id)
                return Attempt(row.id, "delivered", f"HTTP {code}")
            text = resp.text.strip().replace("\n", " ")[:300]
            if code in s.retry_statuses or code >= 500:
                problem = f"{s.peer} answered HTTP {code}: {text}"
                retry_after = _retry_after(resp)
            else:
                reason = f"{s.peer} refused the result: HTTP {code}: {text}"
                if 300 <= code < 400:
                    reason = (
                        f"{s.peer} answered HTTP {code} (redirect to "
                        f"{resp.headers.get('location', '?')}): configure the final URL"
                    )
                await asyncio.to_thread(store.mark_failed, self.db, row.id, reason)
                log.warning("outbox row %s failed for good: %s", row.id, reason)
                return Attempt(row.id, "failed", reason)
        delay = backoff_delay(row.attempts + 1, s.backoff_base_s, s.backoff_max_s, self.rng)
        if retry_after is not None:
            delay = max(delay, min(retry_after, s.backoff_max_s))
        detail = f"{problem}; attempt {row.attempts + 1}, next in {delay:.1f} s"
        await asyncio.to_thread(store.schedule_retry, self.db, row.id, _stamp(delay), detail)
        log.info("outbox row %s: %s", row.id, detail)
        return Attempt(row.id, "retry", detail)


@contextlib.asynccontextmanager
async def outbox_push(
    db: Database, mes_url: str | None, **settings: float
) -> AsyncIterator[OutboxPusher | None]:
    """Run the pusher for the duration of the block when `mes_url` is set (else yield None).

        async with outbox_push(db, config.mes_url) as pusher:
            ...  # serve; `pusher.wake()` after a run finished delivers at once
    """
    if not mes_url:
        yield None
        return
    pusher = OutboxPusher(db, PushSettings(url=mes_url, **settings))  # type: ignore[arg-type]
    pusher.start()
    try:
        yield pusher
    finally:
        await pusher.stop()
