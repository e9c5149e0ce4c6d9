"""`srt-station fixture status|home|move|stop|reset|check`: the fixture by hand (technicians).

`check` is the commissioning tool: it exercises a fixture against register map v1 item by
item (station.fixture.check) and exits 1 when an item fails.

A fault 30 (heartbeat lost) latched when an earlier session ended is expected, not an
alarm: `home` and `move` clear it (and say so) before acting, `status` explains it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import sys
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING

from station.cli import CommandError

if TYPE_CHECKING:
    from station.fixture.client import ModbusFixture
    from station.fixture.interface import AxisStatus, FixtureStatus
    from station.fixture.settings import FixtureSettings

ACTIONS = ("status", "home", "move", "stop", "reset", "check")


def register(p: argparse.ArgumentParser) -> None:
    p.description = ("Talk to the fixture controller directly: read its status, home, move "
                     "one axis and wait until it is in position, stop, or reset faults; "
                     "`check` exercises a fixture against register map v1 item by item "
                     "(docs/fixture-register-map.md) and exits 1 when an item fails. Ctrl-C "
                     "during a move stops the axes.")
    p.add_argument("action", choices=ACTIONS, help="what to do")
    p.add_argument("--config", metavar="STATION.toml",
                   help="take the fixture link from this station config ([fixture] table)")
    p.add_argument("--host", help="Modbus TCP host (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="Modbus TCP port (default 502)")
    p.add_argument("--unit", type=int, help="Modbus unit id (default 1)")
    p.add_argument("--axis", choices=("inner", "outer"),
                   help="axis (move: required; home/stop/reset: default both)")
    p.add_argument("--deg", type=float,
                   help="move: target angle, deg (or step with --relative); check: the size "
                   "of its small moves (default 5)")
    p.add_argument("--relative", action="store_true", help="move: --deg is a step, not a target")
    p.add_argument("--vel", type=float, help="move: velocity, deg/s (default from settings)")
    p.add_argument("--acc", type=float, help="move: acceleration, deg/s^2 (default from settings)")
    p.add_argument("--heartbeat-timeout-ms", type=int,
                   help="fixture watchdog, ms of fixture time (default from settings, 1000); "
                   "a simulated fixture at --speed X needs about X times more")
    p.add_argument("--timeout", type=float, default=120.0,
                   help="home/move: seconds to wait for in-position (default 120)")
    p.add_argument("--json", action="store_true",
                   help="print the final status (check: the report) as one JSON object")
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
    if args.action == "check":
        return _check(args, settings)
    if args.action == "move" and (args.axis is None or args.deg is None):
        raise CommandError("move needs --axis inner|outer and --deg X")
    try:
        status = asyncio.run(_session(
            settings, _action(args, settings), observe_only=args.action == "status",
            clear_watchdog=args.action in ("home", "move"),
        ))  # fmt: skip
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


def _check(args: argparse.Namespace, settings: FixtureSettings) -> int:
    from station.fixture.check import FixtureCheck, format_item

    step = args.deg if args.deg is not None else 5.0
    if not 0 < step <= 45:
        raise CommandError(f"check: --deg must be in (0, 45], got {step:g}")
    check = FixtureCheck(
        settings, step_deg=step, vel_dps=args.vel or 5.0, acc_dps2=args.acc or 20.0,
        on_item=None if args.json else lambda i: print(format_item(i), flush=True),
    )  # fmt: skip
    if not args.json:
        print(f"fixture check of {check.fx.where} against register map v1 "
              "(docs/fixture-register-map.md); the axes will move", flush=True)
    report = asyncio.run(check.run())
    if args.json:
        print(json.dumps(report.as_dict(), indent=2))
    else:
        print(report.summary())
    return 0 if report.verdict == "PASS" else 1


async def _session(
    settings: FixtureSettings,
    act: Callable[[ModbusFixture], Awaitable[None]],
    observe_only: bool = False,
    clear_watchdog: bool = False,
) -> FixtureStatus:
    from station.fixture.client import ModbusFixture
    from station.fixture.errors import FixtureError

    fx = ModbusFixture(settings)
    await fx.connect(observe_only=observe_only)
    try:
        if clear_watchdog:
            await _clear_latched_watchdog(fx)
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


async def _clear_latched_watchdog(fx: ModbusFixture) -> None:
    """A fault 30 found at the start of a session was latched after an earlier one ended:
    say so, and clear it (other faults are left for the operator to look at)."""
    tripped = (await fx.status()).watchdog_tripped
    if tripped:
        print(f"note: {' and '.join(tripped)} axis had fault 30 (heartbeat lost) latched: "
              f"the fixture's watchdog tripped after an earlier session stopped its "
              f"heartbeat; clearing it (FAULT_RESET)", file=sys.stderr, flush=True)
        await fx.fault_reset(tripped[0] if len(tripped) == 1 else None)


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
    if st.watchdog_tripped:
        lines.append(
            f"watchdog: fault 30 (heartbeat lost) latched on {' and '.join(st.watchdog_tripped)}"
            ": the fixture stopped because HEARTBEAT did not change for "
            f"{st.heartbeat_timeout_ms} ms (usually an earlier station session that ended); "
            "`fixture home`, `fixture move` or `fixture reset` clear it, a run clears it "
            "at its start"
        )
    return "\n".join(lines)
