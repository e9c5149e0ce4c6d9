"""`srt-station serve`: the web station (operator panel, engineer pages, admin, /api/v1).

With `--sim` the simulated fixture (Modbus TCP on loopback) and IMU (pseudo-terminal) are
started too and driven by one physics model, so a new user sees a working station at once.
Without it the fixture and IMU of the station config (`--config FILE`) are used.
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import os
import secrets
import socket
import sys
from pathlib import Path
from typing import Any

from station.cli import CommandError
from station.store import Database, SchemaError, open_database
from station.store import users as store_users

DEFAULT_DB = "var/station.db"
ADMIN_NAME = "admin"
ADMIN_PASSWORD_ENV = "SRT_ADMIN_PASSWORD"


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim", action="store_true",
                   help="start a simulated fixture and IMU and calibrate a simulated unit")
    p.add_argument("--host", default=None,
                   help="address to listen on (default 127.0.0.1, or [web] host of --config)")
    p.add_argument("--port", type=int, default=None,
                   help="port (default 8000, or [web] port of --config)")
    p.add_argument("--db", default=None,
                   help=f"station database (default {DEFAULT_DB}, or [station] database)")
    p.add_argument("--config", default=None, help="station config (TOML): site, IMU, fixture")
    p.add_argument("--profile", default=None,
                   help="product profile (TOML; default profiles/default.toml)")
    p.add_argument("--speed", type=float, default=20.0,
                   help="with --sim: simulated time runs this many times faster (default 20)")
    p.add_argument("--grade", default="tactical", choices=("navigation", "tactical", "mems"),
                   help="with --sim: grade of the simulated unit (default tactical)")
    p.add_argument("--seed", type=int, default=1, help="with --sim: seed of the simulated unit")
    p.add_argument("--slots", type=int, default=1,
                   help="with --sim: simulated units on the fixture, each on its own "
                   "pseudo-terminal (default 1)")
    p.set_defaults(func=_serve)


def ensure_admin(db: Database) -> tuple[str, str | None] | None:
    """Create the first admin account when there is none: None if there was one, else
    (name, password), the password None when it came from $SRT_ADMIN_PASSWORD (whoever set
    it knows it; it is never printed) and the generated one otherwise (shown once)."""
    with db.write() as conn:
        if store_users.count_admins(conn) > 0:
            return None
        chosen = os.environ.get(ADMIN_PASSWORD_ENV)
        password = chosen or secrets.token_urlsafe(12)
        name = ADMIN_NAME
        if store_users.get_user_by_name(conn, name) is not None:
            name = f"{ADMIN_NAME}-{secrets.token_hex(2)}"
        try:
            store_users.create_user(conn, name, "admin", password)
        except store_users.UserError as e:
            raise CommandError(f"cannot create the first admin: {e} (${ADMIN_PASSWORD_ENV})") from e
        store_users.audit(conn, None, "user.create", f"user:{name}",
                          {"role": "admin", "first_admin": True})
    return name, None if chosen else password


def first_admin_message(name: str, password: str | None) -> str:
    """What `serve` prints about the first admin: the password only when generated."""
    secret = (f"password from ${ADMIN_PASSWORD_ENV}" if password is None else
              f"password {password!r} (not shown again)")
    return f"First admin account created: user {name!r}, {secret}. Log in and add " \
           "operators under Users."


def _serve(args: argparse.Namespace) -> int:
    from app.server import bound_port, serve_station
    from app.settings import station_settings
    from station.config import ConfigError, load_profile, load_station_config

    try:
        config = load_station_config(args.config) if args.config else None
        profile = load_profile(args.profile or (config.profile if config else None))
    except (ConfigError, OSError) as e:
        raise CommandError(str(e)) from e
    if config is None and not args.sim:
        raise CommandError("no hardware configured: give --config FILE (site, IMU, fixture) "
                           "or --sim for the simulated station")
    db_path = Path(args.db or (config.database if config else DEFAULT_DB))
    host = args.host or (config.web_host if config else "127.0.0.1")
    port = args.port if args.port is not None else (config.web_port if config else 8000)
    if args.sim and args.speed <= 0:
        raise CommandError(f"--speed must be positive, got {args.speed}")
    if not 1 <= args.slots <= 64 or (args.slots != 1 and not args.sim):
        raise CommandError(f"--slots {args.slots}: give 1 to 64 simulated units with --sim "
                           "(a real fixture's slots are the station config's [[slots]])")
    sock = listen(host, port)  # before anything starts: an address in use is one line
    try:
        db_path.parent.mkdir(parents=True, exist_ok=True)
        db = open_database(db_path)
    except (SchemaError, OSError) as e:
        sock.close()
        raise CommandError(str(e)) from e

    # What the station starts with, in the log (journald under systemd).
    from station import __version__
    from station.store import disk

    print(f"srt-station {__version__} starting: config {args.config or 'none (simulator)'}, "
          f"database {db_path.resolve()} (schema version {db.schema_version()}); "
          f"{disk.usage(db).describe()}", flush=True)
    created = ensure_admin(db)
    station_name = config.station_name if config else "sim-station"
    settings = station_settings(db_path, station_name, config)

    async def make_station() -> Any:  # StationService, imported only when serving
        if args.sim:
            from station.runner.sim import build_sim_station

            service = await build_sim_station(
                db, profile, grade=args.grade, seed=args.seed, speed=args.speed,
                site=config.site if config else None, station_name=station_name,
                slots=args.slots)
            if config is not None:
                service.raw_buffer_s = config.raw_buffer_s
            return service
        from station.fixture.client import ModbusFixture
        from station.imu.reader import SerialImuReader
        from station.runner.service import StationService

        assert config is not None
        return StationService(db, ModbusFixture(config.fixture),
                              [SerialImuReader(s) for s in config.slots],
                              station_name=station_name, site=config.site, profile=profile,
                              station_config=config.body, raw_buffer_s=config.raw_buffer_s)

    def ready(server: Any, station: Any) -> None:
        url = f"http://{host}:{bound_port(server)}/"
        units = f"{args.slots} simulated {args.grade} units" if args.slots > 1 else \
            f"simulated {args.grade} unit"
        mode = f"{units}, speed x{args.speed:g}" if args.sim else "hardware"
        print(f"SRT station at {url} ({mode}; database {db_path})", flush=True)
        if created:
            print(first_admin_message(*created), flush=True)
        if host not in ("127.0.0.1", "localhost", "::1"):
            tls = config is not None and config.web_behind_tls
            print(f"warning: listening on {host}, reachable from the network"
                  + ("" if tls else ": passwords and session cookies cross it in clear text; "
                     "put the station behind a TLS reverse proxy and set [web] behind_tls "
                     "(README, 'Behind TLS')"), flush=True)
        print("Stop with Ctrl-C.", flush=True)

    async def main() -> None:
        # Results go to the MES and runs to the fleet from the outbox while the station
        # serves ([mes] url, [fleet] url and token).
        from station.mes.fleet import fleet_push
        from station.mes.push import outbox_push

        retention = None
        if config is not None and config.keep_raw_days and config.fleet_url \
                and config.fleet_token:
            from station.mes.retention import keep_raw_days

            # Raw data older than [storage] keep_raw_days, once the fleet holds them.
            retention = asyncio.create_task(keep_raw_days(
                db, config.keep_raw_days, config.fleet_url, config.fleet_token))
        try:
            async with (outbox_push(db, config.mes_url if config else None),
                        fleet_push(db, config.fleet_url if config else None,
                                   config.fleet_token if config else None)):
                await serve_station(settings, db, make_station, host=host, port=port,
                                    on_ready=ready, sock=sock)
        finally:
            if retention is not None:
                retention.cancel()
            _exit_watchdog(SHUTDOWN_LIMIT_S)

    try:
        asyncio.run(main())
    except OSError as e:
        raise CommandError(f"cannot serve on {host}:{port}: {e}") from e
    finally:
        sock.close()
        db.close()
    return 0


def listen(host: str, port: int) -> socket.socket:
    """A TCP socket bound to host:port for the server (it listens when serving starts);
    CommandError when the address is taken or not this machine's."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise CommandError(f"cannot serve on {host}:{port}: {e.strerror}: give an address "
                           "of this machine (--host or [web] host)") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(address)
    except OSError as e:
        sock.close()
        hint = ("another program listens there: stop it or choose another --port ([web] port)"
                if e.errno == errno.EADDRINUSE else "give an address of this machine")
        raise CommandError(f"cannot serve on {host}:{port}: {e.strerror}; {hint}") from None
    sock.set_inheritable(False)
    return sock


#: Longest the process may take to exit once the server has stopped, s.
SHUTDOWN_LIMIT_S = 20.0


def _exit_watchdog(limit_s: float) -> None:
    """Make sure Ctrl-C ends the station: if the process still runs `limit_s` after the
    server stopped (a device thread or executor job that does not finish), print every
    thread's stack to stderr, so the cause can be found, and exit with 130. Nothing is
    lost by exiting: every raw-data chunk and result is committed to SQLite as it comes."""
    import faulthandler
    import threading

    def watch() -> None:
        if not done.wait(limit_s):
            print(f"srt-station serve: shutdown took more than {limit_s:g} s; thread stacks:",
                  file=sys.stderr, flush=True)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            sys.stderr.flush()
            os._exit(130)

    done = threading.Event()
    threading.Thread(target=watch, name="exit-watchdog", daemon=True).start()
