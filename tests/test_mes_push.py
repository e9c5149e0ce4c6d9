"""Outbox push against a real HTTP receiver on loopback that fails, hangs and restarts."""

from __future__ import annotations

import asyncio
import json
import random
import threading
import time

import pytest
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from station.mes.push import OutboxPusher, PushSettings, backoff_delay
from station.store import open_database
from station.store import outbox as store
from tests.test_api_support import ServerThread, free_port, store_light_run


class Receiver:
    """A stand-in MES: stores each result once per Idempotency-Key, answering as planned.

    plan: behaviours consumed one per request: 'ok', '503', '429', '400', 'hang' (answer
    only after `hang_s`, having stored the result: a response lost to the client's timeout).
    """

    def __init__(self, hang_s: float = 1.0) -> None:
        self.lock = threading.Lock()
        self.plan: list[str] = []
        self.stored: dict[str, dict] = {}
        self.store_count: dict[str, int] = {}
        self.requests: list[tuple[float, str, str]] = []  # (time, key, behaviour)
        self.hang_s = hang_s
        self.app = FastAPI()
        self.app.post("/results")(self.results)

    async def results(self, request: Request) -> JSONResponse:
        key = request.headers.get("idempotency-key", "")
        body = json.loads(await request.body())
        with self.lock:
            what = self.plan.pop(0) if self.plan else "ok"
            self.requests.append((time.monotonic(), key, what))
        if what in ("503", "429", "400"):
            return JSONResponse({"error": f"planned {what}"}, status_code=int(what))
        with self.lock:
            if key not in self.stored:
                self.stored[key] = body
                self.store_count[key] = self.store_count.get(key, 0) + 1
        if what == "hang":
            await asyncio.sleep(self.hang_s)
        return JSONResponse({"stored": key})


def _settings(url: str, **kw) -> PushSettings:
    base = dict(timeout_s=0.3, backoff_base_s=0.05, backoff_max_s=0.4, idle_poll_s=0.1)
    base.update(kw)
    return PushSettings(url=url, **base)


async def _wait_for(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not await asyncio.to_thread(cond):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


def _statuses(db) -> dict[str, int]:
    st = store.delivery_state(db)
    return {"pending": st.pending, "delivered": st.delivered, "failed": st.failed}


async def test_every_run_delivered_once_across_outages_timeouts_and_restarts(tmp_path):
    path = tmp_path / "station.db"
    db = open_database(path)
    receiver = Receiver(hang_s=0.8)
    port = free_port()
    server = ServerThread(receiver.app, port).start()
    url = f"http://127.0.0.1:{port}/results"
    for i in range(8):
        store_light_run(db, f"PUSH-{i}", outbox=True)
    receiver.plan = ["503", "503", "hang", "ok", "429", "hang", "ok", "503"]
    pusher = OutboxPusher(db, _settings(url), rng=random.Random(1))
    pusher.start()
    await _wait_for(lambda: _statuses(db)["delivered"] >= 4, 20, "first deliveries")

    # The MES goes down (connection refused) while more runs finish, then comes back.
    await asyncio.to_thread(server.stop)
    for i in range(8, 12):
        store_light_run(db, f"PUSH-{i}", outbox=True)
        pusher.wake()
    await asyncio.sleep(0.6)
    pending = store.list_rows(db, "pending")
    assert pending and any("cannot reach the MES" in (r.last_error or "") for r in pending)
    server = ServerThread(receiver.app, port).start()

    # The station restarts mid-request: the MES stores the result, the response is lost.
    with receiver.lock:
        receiver.plan = ["hang"]
        seen = len(receiver.requests)
    await _wait_for(lambda: any(w == "hang" for _, _, w in receiver.requests[seen:]), 10,
                    "a hanging request")
    await pusher.stop()
    db.close()
    for i in range(12, 15):  # runs finished by the restarted station before delivery resumes
        db2 = open_database(path)
        store_light_run(db2, f"PUSH-{i}", outbox=True)
        db2.close()
    db = open_database(path)
    pusher = OutboxPusher(db, _settings(url), rng=random.Random(2))
    pusher.start()
    await _wait_for(lambda: _statuses(db)["delivered"] == 15, 30, "all 15 delivered")
    await asyncio.sleep(0.5)  # nothing delivered is sent again
    n_requests = len(receiver.requests)
    await asyncio.sleep(0.5)
    assert len(receiver.requests) == n_requests
    await pusher.stop()
    await asyncio.to_thread(server.stop)

    rows = store.list_rows(db)
    assert _statuses(db) == {"pending": 0, "delivered": 15, "failed": 0}
    keys = {r.idempotency_key for r in rows}
    assert set(receiver.stored) == keys
    assert all(n == 1 for n in receiver.store_count.values())
    sent = [k for _, k, _ in receiver.requests]
    assert len(sent) > len(keys), "the failures above must have caused re-sends"
    for r in rows:  # the MES received the payload stored with the run
        assert receiver.stored[r.idempotency_key] == json.loads(r.payload)
        assert r.delivered_at is not None
    db.close()


async def test_refusals_fail_with_reason_and_408_429_are_retried(tmp_path):
    db = open_database(tmp_path / "station.db")
    receiver = Receiver()
    server = ServerThread(receiver.app).start()
    a = store_light_run(db, "REFUSE-1", outbox=True)
    b = store_light_run(db, "REFUSE-2", outbox=True)
    receiver.plan = ["400", "429", "ok"]
    pusher = OutboxPusher(db, _settings(server.url + "/results"), rng=random.Random(3))
    pusher.start()
    await _wait_for(lambda: _statuses(db)["delivered"] == 1, 10, "the second row")
    await pusher.stop()
    server.stop()
    by_run = {r.run_id: r for r in store.list_rows(db)}
    assert by_run[a].status == "failed"
    assert "HTTP 400" in by_run[a].last_error and "planned 400" in by_run[a].last_error
    assert by_run[b].status == "delivered" and by_run[b].attempts == 2
    st = store.delivery_state(db)
    assert st.failed == 1 and st.rows[0].status == "failed"  # failed rows listed first
    assert store.requeue(db, by_run[a].id)
    assert store.get(db, by_run[a].id).status == "pending"
    db.close()


def test_backoff_is_exponential_jittered_and_capped():
    rng = random.Random(0)
    for attempts in range(1, 30):
        nominal = min(60.0, 1.0 * 2 ** (attempts - 1))
        for _ in range(20):
            d = backoff_delay(attempts, 1.0, 60.0, rng)
            assert nominal / 2 <= d <= nominal
    draws = {round(backoff_delay(5, 1.0, 60.0, rng), 6) for _ in range(50)}
    assert len(draws) > 40  # jittered, not a fixed schedule


def test_settings_are_validated():
    with pytest.raises(ValueError, match="http"):
        PushSettings(url="ftp://mes")
    with pytest.raises(ValueError, match="timeout_s"):
        PushSettings(url="http://127.0.0.1:1/x", timeout_s=0)


async def test_outbox_push_runs_only_with_a_url(tmp_path):
    from station.mes.push import outbox_push

    db = open_database(tmp_path / "station.db")
    async with outbox_push(db, None) as nothing:
        assert nothing is None
    receiver = Receiver()
    server = ServerThread(receiver.app).start()
    async with outbox_push(db, server.url + "/results", idle_poll_s=0.1) as pusher:
        assert pusher is not None
        store_light_run(db, "CTX-1", outbox=True)
        pusher.wake()
        await _wait_for(lambda: _statuses(db)["delivered"] == 1, 10, "delivery")
    server.stop()
    assert len(receiver.stored) == 1
    db.close()


_PUSHER_PROCESS = """
import asyncio, sys
from station.mes.push import OutboxPusher, PushSettings
from station.store import open_database

async def main():
    db = open_database(sys.argv[1])
    settings = PushSettings(url=sys.argv[2], timeout_s=2.0, backoff_base_s=0.05,
                            backoff_max_s=0.3, idle_poll_s=0.1)
    await OutboxPusher(db, settings).run()

asyncio.run(main())
"""


async def test_delivery_survives_a_killed_station_process(tmp_path):
    """SIGKILL of the process that delivers, mid-request; a new process finishes the job."""
    import signal
    import subprocess
    import sys

    path = tmp_path / "station.db"
    db = open_database(path)
    for i in range(6):
        store_light_run(db, f"KILL-{i}", outbox=True)
    receiver = Receiver(hang_s=1.5)
    server = ServerThread(receiver.app).start()
    url = server.url + "/results"
    receiver.plan = ["ok", "ok", "hang"]  # the third result is stored, its answer never read

    def spawn() -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-c", _PUSHER_PROCESS, str(path), url])

    first = spawn()
    try:
        await _wait_for(lambda: len(receiver.requests) >= 3, 20, "the hanging request")
        await asyncio.sleep(0.2)
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        assert _statuses(db)["delivered"] == 2
        second = spawn()
        try:
            await _wait_for(lambda: _statuses(db)["delivered"] == 6, 30, "all 6 delivered")
        finally:
            second.terminate()
            second.wait(10)
    finally:
        if first.poll() is None:
            first.kill()
        server.stop()
    keys = {r.idempotency_key for r in store.list_rows(db)}
    assert set(receiver.stored) == keys and all(n == 1 for n in receiver.store_count.values())
    hung_key = receiver.requests[2][1]
    assert [k for _, k, _ in receiver.requests].count(hung_key) == 2  # re-sent, stored once
    db.close()
