"""`srt-station fixture status|home|move|stop|reset`: drive the fixture by hand (technicians)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

from station.cli import CommandError

if TYPE_CHECKING:
    from station.fixture.client import ModbusFixture
    from station.fixture.interface import AxisStatus, FixtureStatus
    from station.fixture.settings import FixtureSettings

ACTIONS = ("status", "home", "move", "stop", "reset")


def register(p: argparse.ArgumentParser) -> None:
    p.description = ("Talk to the fixture controller directly: read its status, home, move "
                     "one axis and wait until it is in position, stop, or reset faults. "
                     "Ctrl-C during a move stops the axes.")
    p.add_argument("action", choices=ACTIONS, help="what to do")
    p.add_argument("--config", metavar="STATION.toml",
                   help="take the fixture link from this station config ([fixture] table)")
    p.add_argument("--host", help="Modbus TCP host (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="Modbus TCP port (default 502)")
    p.add_argument("--unit", type=int, help="Modbus unit id (default 1)")
    p.add_argument("--axis", choices=("inner", "outer"),
                   help="axis (move: required; home/stop/reset: default both)")
    p.add_argument("--deg", type=float, help="move: target angle, deg (or step with --relative)")
    p.add_argument("--relative", action="store_true", help="move: --deg is a step, not a target")
    p.add_argument("--vel", type=float, help="move: velocity, deg/s (default from settings)")
    p.add_argument("--acc", type=float, help="move: acceleration, deg/s^2 (default from settings)")
    p.add_argument("--heartbeat-timeout-ms", type=int,
                   help="fixture watchdog, ms of fixture time (default from settings, 1000); "
                   "a simulated fixture at --speed X needs about X times more")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="home/move: seconds to wait for in-position (default 120)")
    p.add_argument("--json", action="store_true", help="print the final status as one JSON object")
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> FixtureSettings:
    from station.fixture.settings import FixtureSettings, FixtureSettingsError

    if args.config:
        from station.config import ConfigError, load_station_config

        try:
            base: FixtureSettings = load_station_config(args.config).fixture
        except (ConfigError, OSError) as e:
            raise CommandError(str(e)) from None
    else:
        base = FixtureSettings()
    changes = {
        k: v
        for k, v in (
            ("host", args.host), ("port", args.port), ("unit_id", args.unit),
            ("heartbeat_timeout_ms", args.heartbeat_timeout_ms),
        )
        if v is not None
    }
    if changes:
        changes["transport"] = "tcp" if "host" in changes or "port" in changes else base.transport
    try:
        settings = dataclasses.replace(base, **changes)
        settings.validate()
    except FixtureSettingsError as e:
        raise CommandError(str(e)) from None
    return settings


def run(args: argparse.Namespace) -> int:
    from station.fixture.errors import FixtureError

    # Every pymodbus failure reaches the user as one FixtureError line; its own log lines
    # would only repeat it less clearly.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    settings = settings_from_args(args)
    if args.action == "move" and (args.axis is None or args.deg is None):
        raise CommandError("move needs --axis inner|outer and --deg X")
    try:
        status = asyncio.run(
            _session(settings, _action(args, settings), observe_only=args.action == "status")
        )
    except FixtureError as e:
        raise CommandError(str(e)) from None
    except ValueError as e:
        raise CommandError(str(e)) from None
    if args.json:
        print(json.dumps(status.as_dict(), indent=2))
    else:
        print(format_status(status))
    return 0


def _action(
    args: argparse.Namespace, s: FixtureSettings
) -> Callable[[ModbusFixture], Awaitable[None]]:
    async def act(fx: ModbusFixture) -> None:
        if args.action == "home":
            await fx.enable(args.axis)
            await fx.home(args.axis, timeout_s=args.timeout)
        elif args.action == "move":
            vel = args.vel if args.vel is not None else s.default_vel_dps
            acc = args.acc if args.acc is not None else s.default_acc_dps2
            await fx.enable(args.axis)
            if args.relative:
                await fx.move_relative(args.axis, args.deg, vel, acc)
            else:
                await fx.move_absolute(args.axis, args.deg, vel, acc)
            await fx.wait_in_position(args.axis, timeout_s=args.timeout)
        elif args.action == "stop":
            await fx.stop(args.axis)
            await fx.wait_standstill(args.axis, timeout_s=args.timeout)
        elif args.action == "reset":
            await fx.fault_reset(args.axis)

    return act


async def _session(
    settings: FixtureSettings,
    act: Callable[[ModbusFixture], Awaitable[None]],
    observe_only: bool = False,
) -> FixtureStatus:
    from station.fixture.client import ModbusFixture
    from station.fixture.errors import FixtureError

    fx = ModbusFixture(settings)
    await fx.connect(observe_only=observe_only)
    try:
        try:
            await act(fx)
        except (asyncio.CancelledError, FixtureError):
            # Interrupted or failed mid-action: leave the fixture standing.
            with contextlib.suppress(FixtureError):
                await fx.stop()
            raise
        return await fx.status()
    finally:
        await fx.close()


def _flags(a: AxisStatus) -> str:
    names = [
        ("READY", a.ready), ("ENABLED", a.enabled), ("MOVING", a.moving),
        ("IN_POSITION", a.in_position), ("HOMED", a.homed), ("AT_RATE", a.at_rate),
        ("FAULT", a.fault), ("ESTOP", a.estop), ("LIMIT+", a.limit_pos), ("LIMIT-", a.limit_neg),
    ]  # fmt: skip
    return " ".join(n for n, on in names if on) or "-"


def format_status(st: FixtureStatus) -> str:
    lines = [f"{'axis':<6} {'pos deg':>11} {'vel deg/s':>10} {'err deg':>9}  flags / fault"]
    for a in (st.inner, st.outer):
        fault = f"  fault {a.fault_code}: {a.fault_text}" if a.fault_code else ""
        lines.append(
            f"{a.axis:<6} {a.act_pos_deg:11.4f} {a.act_vel_dps:10.3f} {a.pos_err_deg:9.4f}  "
            f"{_flags(a)}{fault}"
        )
    lines.append(
        f"e-stop {'PRESSED' if st.estop else 'released'}, "
        f"door {'OPEN' if st.door_open else 'closed'}, "
        f"software stop {'ON' if st.sw_stop else 'off'}, heartbeat {st.heartbeat} "
        f"(timeout {st.heartbeat_timeout_ms} ms), device {st.device_id:#06x} "
        f"firmware {st.firmware_version}"
    )
    return "\n".join(lines)
