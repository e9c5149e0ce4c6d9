"""Run the web station under uvicorn together with its StationService, in one event loop.

The station's drivers (Modbus client, serial reader) and the simulators live on the
event loop that serves the pages, so the service is started inside `serve_station`
rather than by uvicorn's lifespan: `srt-station serve` and the browser tests both use it.
"""

from __future__ import annotations

import asyncio
import contextlib
import signal
import socket
import threading
from collections.abc import Awaitable, Callable, Generator

import uvicorn

from app.main import create_app
from app.middleware.read_timeout import timed_http
from app.settings import AppSettings
from station.runner.service import StationService
from station.store import Database

StationFactory = Callable[[], Awaitable[StationService | None]]


async def serve_station(
    settings: AppSettings,
    db: Database,
    make_station: StationFactory,
    *,
    host: str = "127.0.0.1",
    port: int = 8000,
    on_ready: Callable[[uvicorn.Server, StationService | None], None] | None = None,
    should_exit: asyncio.Event | None = None,
    log_level: str = "warning",
    sock: socket.socket | None = None,
) -> None:
    """Build and start the station, serve the app until stopped, then stop the station.

    `port=0` picks a free port; `on_ready(server, station)` is called once listening (the
    bound port is in `server.servers[0].sockets[0]`). Setting `should_exit` stops the
    server, as does SIGINT/SIGTERM. `sock`: a socket the caller has bound already (to
    report an address in use before anything starts); it replaces `host` and `port`.
    """
    server: _Server | None = None
    station = await make_station()
    if station is not None:
        await station.start()
    try:
        app = create_app(settings, station=station, db=db)
        # An operator panel's event stream never ends by itself while a run goes on:
        # without a graceful-shutdown timeout Ctrl-C would wait for the run to finish.
        # proxy_headers off: uvicorn would believe X-Forwarded-For from 127.0.0.1, so any
        # local client could name itself; the app decides whom to believe ([web]
        # trusted_proxies, app/middleware/peer.py).
        config = uvicorn.Config(app, host=host, port=port, log_level=log_level,
                                lifespan="on", access_log=False, timeout_graceful_shutdown=3,
                                proxy_headers=False, server_header=False,
                                http=timed_http(settings.request_timeout_s))
        server = _Server(config)

        async def watch() -> None:
            while not server.started:
                await asyncio.sleep(0.02)
            if on_ready is not None:
                on_ready(server, station)
            if should_exit is not None:
                await should_exit.wait()
                server.should_exit = True

        watcher = asyncio.create_task(watch())
        try:
            await server.serve(sockets=[sock] if sock is not None else None)
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
    finally:
        if station is not None:
            await station.stop()
    # Ctrl-C: everything is stopped in order; now say so (the CLI exits with 130).
    if server is not None and server.interrupted:
        raise KeyboardInterrupt


def bound_port(server: uvicorn.Server) -> int:
    return int(server.servers[0].sockets[0].getsockname()[1])


class _Server(uvicorn.Server):
    """uvicorn's server, but SIGINT/SIGTERM only ask it to stop.

    uvicorn restores the previous handlers after serving and raises the signal again;
    under asyncio.run that cancels the main task in the middle of stopping the station,
    and a half-stopped simulator then kept the process from exiting (seen 1 in 8 Ctrl-C).
    Here the signal is only noted; serve_station stops the station in order and then
    raises KeyboardInterrupt itself."""

    interrupted = False

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def on_signal(sig: int, frame: object) -> None:
            self.interrupted = True
            if self.should_exit and sig == signal.SIGINT:
                self.force_exit = True  # a second Ctrl-C: do not wait for connections
            self.should_exit = True

        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
