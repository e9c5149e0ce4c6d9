"""`srt-station sim fixture`: run the simulated fixture alone, on Modbus TCP or RTU.

Options give it the behaviours of real fixtures (station.sim.fixture_server): a ringing
servo, an idle watchdog, injected Modbus exceptions, the minimal map without the reject
registers; and defects for trying `srt-station fixture check` (a wrong map version, a
watchdog that never trips).
"""

from __future__ import annotations

import argparse
import asyncio
import re
import sys
from typing import TYPE_CHECKING

from station.cli import CommandError

if TYPE_CHECKING:
    from station.sim.fixture_server import InjectedException, SimFixtureConfig


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fixture",
        help="run the simulated two-axis fixture as a Modbus TCP (or RTU) server",
        description="A simulated fixture controller speaking register map v1 "
        "(docs/fixture-register-map.md) on Modbus TCP, or Modbus RTU on a serial device, for "
        "trying station software or tools without hardware. Runs until Ctrl-C.",
    )
    p.add_argument("--port", type=int, default=None,
                   help="TCP port to listen on (0: any free port, printed); required for TCP")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--rtu", metavar="DEVICE",
                   help="serve Modbus RTU on this serial device (e.g. one end of a null-modem "
                   "cable or a pty) instead of TCP")
    p.add_argument("--baud", type=int, default=115200, help="RTU line rate (default 115200)")
    p.add_argument("--unit", type=int, default=1, help="Modbus unit id (default 1)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated time runs this many times faster than the wall clock")
    p.add_argument("--inner-deg", type=float, default=0.0,
                   help="inner axis angle at power-up, deg (default 0)")
    p.add_argument("--outer-deg", type=float, default=0.0,
                   help="outer axis angle at power-up, deg (default 0)")
    b = p.add_argument_group("behaviours of real fixtures")
    b.add_argument("--ring-mdeg", type=float, default=0.0,
                   help="servo ringing after every motion: first overshoot, mdeg (0: none)")
    b.add_argument("--ring-hz", type=float, default=2.0, help="ring frequency (default 2 Hz)")
    b.add_argument("--ring-damping", type=float, default=0.1,
                   help="ring damping ratio, 0..1 (default 0.1)")
    b.add_argument("--idle-watchdog", action="store_true",
                   help="the watchdog trips also when no axis moves")
    b.add_argument("--minimal-map", action="store_true",
                   help="only the mandatory registers (no CMD_REJECT_SEQ/CODE at +25, +26)")
    b.add_argument("--exception", action="append", default=[], metavar="CODE@WHEN",
                   help="answer Modbus exception CODE to one request: WHEN is 'req=N' (the "
                   "N-th request) or 't=S' (the first request after S s of fixture time), "
                   "e.g. 4@t=120; repeatable")
    d = p.add_argument_group("defects, for trying `fixture check`")
    d.add_argument("--map-version", type=int, default=1, help="MAP_VERSION to report")
    d.add_argument("--no-watchdog", action="store_true", help="a watchdog that never trips")
    p.set_defaults(func=run)


def parse_exception(text: str) -> InjectedException:
    from station.sim.fixture_server import InjectedException

    m = re.fullmatch(r"(\d+)@(req|t)=([0-9.]+)", text.strip())
    if not m:
        raise CommandError(f"--exception {text!r}: use CODE@req=N or CODE@t=SECONDS, e.g. 4@t=120")
    code, kind, value = int(m.group(1)), m.group(2), m.group(3)
    try:
        if kind == "req":
            return InjectedException(code, at_request=int(value))
        return InjectedException(code, at_time_s=float(value))
    except ValueError as e:
        raise CommandError(f"--exception {text!r}: {e}") from None


def config_from_args(args: argparse.Namespace) -> SimFixtureConfig:
    from station.sim.fixture_server import SimFixtureConfig
    from station.sim.servo import RingSpec

    ring = None
    if args.ring_mdeg:
        try:
            ring = RingSpec(args.ring_mdeg / 1000.0, args.ring_hz, args.ring_damping)
        except ValueError as e:
            raise CommandError(str(e)) from None
    if not 0 <= args.map_version <= 65535:
        raise CommandError(f"--map-version must be 0..65535, got {args.map_version}")
    return SimFixtureConfig(
        unit_id=args.unit, ring=ring, idle_watchdog=args.idle_watchdog,
        reject_registers=not args.minimal_map, map_version=args.map_version,
        watchdog=not args.no_watchdog, exceptions=[parse_exception(e) for e in args.exception],
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    if not args.speed > 0:
        raise CommandError(f"--speed must be > 0, got {args.speed}")
    if args.rtu is None and args.port is None:
        raise CommandError("give --port PORT (Modbus TCP) or --rtu DEVICE (Modbus RTU)")
    if args.port is not None and not 0 <= args.port <= 65535:
        raise CommandError(f"--port must be 0..65535, got {args.port}")
    if not 1 <= args.unit <= 247:
        raise CommandError(f"--unit must be 1..247, got {args.unit}")
    cfg = config_from_args(args)
    try:
        asyncio.run(_serve(args, cfg))
    except OSError as e:
        where = args.rtu or f"{args.host}:{args.port}"
        raise CommandError(f"cannot serve on {where}: {e.strerror or e}") from None
    return 0


async def _serve(args: argparse.Namespace, cfg: SimFixtureConfig) -> None:
    from station.sim.clock import SimClock
    from station.sim.fixture_server import SimulatedFixture
    from station.sim.physics.axis import Axis
    from station.sim.physics.fixture_model import FixtureTruth

    clock = SimClock(args.speed)
    truth = FixtureTruth(inner=Axis(args.inner_deg), outer=Axis(args.outer_deg))
    sim = SimulatedFixture(truth, clock.now, cfg, host=args.host, port=args.port or 0,
                           serial_port=args.rtu, baudrate=args.baud)
    try:
        await sim.start()
    except RuntimeError as e:  # pymodbus: "Could not start listen, please check address."
        raise OSError(f"address in use or not available ({e})") from None
    if args.rtu:
        where = f"{args.rtu} (Modbus RTU, {args.baud} baud"
    else:
        where = f"{args.host}:{sim.port} (Modbus TCP"
    print(f"simulated fixture listening on {where}, unit {args.unit}, speed {args.speed:g}x)",
          flush=True)
    extras = [n for n, on in (
        (f"servo ring {args.ring_mdeg:g} mdeg at {args.ring_hz:g} Hz", cfg.ring is not None),
        ("idle watchdog", cfg.idle_watchdog), ("minimal map", not cfg.reject_registers),
        (f"MAP_VERSION {cfg.map_version}", cfg.map_version != 1),
        ("no watchdog", not cfg.watchdog),
        (f"{len(cfg.exceptions)} injected exception(s)", bool(cfg.exceptions)),
    ) if on]  # fmt: skip
    if extras:
        print(f"behaviours: {', '.join(extras)}", flush=True)
    if args.speed > 1:
        # The watchdog counts fixture time, so a fast simulation needs a longer timeout.
        ms = min(65535, max(1000, round(args.speed * 1000)))
        print(
            f"heartbeat watchdog runs on simulated time: clients need heartbeat_timeout_ms "
            f">= {ms} (e.g. srt-station fixture ... --heartbeat-timeout-ms {ms})",
            flush=True,
        )
    try:
        await asyncio.Event().wait()
    finally:
        await sim.stop()
        print("simulated fixture stopped", file=sys.stderr)
