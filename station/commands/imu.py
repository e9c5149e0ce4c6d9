"""`srt-station imu monitor`: live packet rate and link health of an IMU, for technicians."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from typing import TYPE_CHECKING

from station.cli import CommandError

if TYPE_CHECKING:
    from station.imu.settings import ImuSettings
    from station.imu.stream import ImuStats


def add_device_options(p: argparse.ArgumentParser) -> None:
    """The IMU's own settings, shared by `imu monitor` and `sim imu`."""
    from station.imu.settings import CODECS, OUTPUTS  # the choices shown by --help
    from station.imu.stim300 import ACCEL_LSB, TERMINATIONS

    p.add_argument("--codec", choices=CODECS, default="kvh1750", help="message format")
    p.add_argument("--rate", type=float, default=1000.0,
                   help="the IMU's sample rate, Hz (default 1000; a STIM300: 125, 250, 500, "
                   "1000 or 2000)")
    p.add_argument("--gyro-output", choices=OUTPUTS, default="increment",
                   help="gyro fields: angle increments or rates (default increment)")
    p.add_argument("--accel-output", choices=OUTPUTS, default="increment",
                   help="accelerometer fields: velocity increments or accelerations "
                   "(default increment)")
    p.add_argument("--accel-range", type=int, choices=sorted(ACCEL_LSB), default=10,
                   help="STIM300 accelerometer range, g (default 10)")
    p.add_argument("--termination", choices=sorted(TERMINATIONS), default="none",
                   help="STIM300 line termination after each datagram (default none)")


def device_settings(args: argparse.Namespace, port: str, **more: object) -> ImuSettings:
    from station.imu.settings import ImuSettings

    try:
        return ImuSettings(
            port=port, codec=args.codec, sample_rate_hz=args.rate, gyro_output=args.gyro_output,
            accel_output=args.accel_output, accel_range_g=args.accel_range,
            termination=args.termination, **more,  # type: ignore[arg-type]
        )  # fmt: skip
    except ValueError as e:
        raise CommandError(str(e)) from None


def register(p: argparse.ArgumentParser) -> None:
    cmds = p.add_subparsers(dest="imu_command", metavar="ACTION", required=True)
    m = cmds.add_parser(
        "monitor", help="show the IMU packet rate and link health (CRC errors, gaps, resyncs)"
    )
    m.add_argument("--port", required=True,
                   help="serial device, pty path or socket://127.0.0.1:PORT")
    m.add_argument("--baud", type=int, default=921600, help="line rate (default 921600)")
    add_device_options(m)
    m.add_argument("--seconds", type=float, default=None,
                   help="stop after this many seconds (default: until Ctrl-C; 5 with --json)")
    m.add_argument("--json", action="store_true",
                   help="print one JSON object with the statistics at the end, nothing else")
    m.set_defaults(func=_monitor)


def _line(s: ImuStats) -> str:
    state = "connected" if s.connected else "NOT CONNECTED"
    health = "ok" if not (s.crc_errors or s.missing or s.resyncs or s.bad_status) else "FAULTS"
    text = (
        f"{state:13} {s.rate_hz:8.1f} Hz  packets {s.packets:9d}  crc {s.crc_errors:5d}  "
        f"missing {s.missing:6d}  resyncs {s.resyncs:4d}  garbage {s.garbage_bytes:7d} B  "
        f"bad status {s.bad_status:5d}  reconnects {s.reconnects:3d}  {health}"
    )
    if s.latency_us is not None:
        text += f"  latency {s.latency_us:.0f} us"
    if s.stale_bytes:
        text += f"  discarded at open {s.stale_bytes} B"
    if s.config_warning:
        text += f"  | warning: {s.config_warning}"
    elif s.last_error and not s.connected:
        text += f"  | {s.last_error}"
    return text


async def _run(settings: ImuSettings, seconds: float | None, live: bool) -> ImuStats:
    from station.imu.reader import SerialImuReader

    # A diagnostic: data that contradict the settings are shown, with the contradiction
    # as a warning (the calibration's reader refuses them).
    reader = SerialImuReader(settings, refuse_mismatch=False)
    await reader.start()
    start = time.monotonic()
    tty = sys.stdout.isatty()
    try:
        while seconds is None or time.monotonic() - start < seconds:
            await asyncio.sleep(min(0.5, seconds - (time.monotonic() - start))
                                if seconds is not None else 0.5)
            if live:
                text = _line(reader.stats)
                if tty:
                    sys.stdout.write("\r" + text[:200].ljust(200))
                else:
                    sys.stdout.write(text + "\n")
                sys.stdout.flush()
    finally:
        stats = reader.stats
        await reader.stop()
        if live and tty:
            sys.stdout.write("\n")
    return stats


def _monitor(args: argparse.Namespace) -> int:
    settings = device_settings(args, args.port, baud=args.baud)
    seconds = args.seconds if args.seconds is not None else (5.0 if args.json else None)
    if seconds is not None and seconds <= 0:
        raise CommandError(f"--seconds must be positive, got {seconds}")
    stats = asyncio.run(_run(settings, seconds, live=not args.json))
    if stats.config_warning and stats.packets:  # without packets, the line below says it
        print(f"srt-station imu: warning: {stats.config_warning}", file=sys.stderr)
    if stats.packets == 0 and stats.reconnects == 0 and not stats.connected:
        # The reader's message ends with its retry plan, which is over now.
        message = (stats.last_error or f"cannot open IMU port {args.port}").split("; retrying")[0]
        raise CommandError(message)
    if args.json:
        out = {"port": args.port, "codec": args.codec, "seconds": seconds, **stats.as_dict()}
        print(json.dumps(out))
    if stats.packets == 0:
        print(f"srt-station imu: no valid packets in {seconds} s"
              + (f": {stats.last_error}" if stats.last_error else ""), file=sys.stderr)
        return 1
    return 0
