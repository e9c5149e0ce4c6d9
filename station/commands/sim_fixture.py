"""`srt-station sim fixture`: run the simulated fixture alone on a Modbus TCP port."""

from __future__ import annotations

import argparse
import asyncio
import sys

from station.cli import CommandError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fixture",
        help="run the simulated two-axis fixture as a Modbus TCP server",
        description="A simulated fixture controller speaking register map v1 on Modbus TCP, "
        "for trying station software or tools without hardware. Runs until Ctrl-C.",
    )
    p.add_argument("--port", type=int, required=True,
                   help="TCP port to listen on (0: any free port, printed)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--unit", type=int, default=1, help="Modbus unit id (default 1)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated time runs this many times faster than the wall clock")
    p.add_argument("--inner-deg", type=float, default=0.0,
                   help="inner axis angle at power-up, deg (default 0)")
    p.add_argument("--outer-deg", type=float, default=0.0,
                   help="outer axis angle at power-up, deg (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.speed > 0:
        raise CommandError(f"--speed must be > 0, got {args.speed}")
    if not 0 <= args.port <= 65535:
        raise CommandError(f"--port must be 0..65535, got {args.port}")
    if not 1 <= args.unit <= 247:
        raise CommandError(f"--unit must be 1..247, got {args.unit}")
    try:
        asyncio.run(_serve(args))
    except OSError as e:
        raise CommandError(f"cannot listen on {args.host}:{args.port}: {e.strerror or e}") from None
    return 0


async def _serve(args: argparse.Namespace) -> None:
    from station.sim.clock import SimClock
    from station.sim.fixture_server import SimFixtureConfig, SimulatedFixture
    from station.sim.physics.axis import Axis
    from station.sim.physics.fixture_model import FixtureTruth

    clock = SimClock(args.speed)
    truth = FixtureTruth(inner=Axis(args.inner_deg), outer=Axis(args.outer_deg))
    sim = SimulatedFixture(
        truth, clock.now, SimFixtureConfig(unit_id=args.unit), host=args.host, port=args.port
    )
    try:
        await sim.start()
    except RuntimeError as e:  # pymodbus: "Could not start listen, please check address."
        raise OSError(f"address in use or not available ({e})") from None
    print(
        f"simulated fixture listening on {args.host}:{sim.port} (Modbus TCP, unit {args.unit}, "
        f"speed {args.speed:g}x)",
        flush=True,
    )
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
