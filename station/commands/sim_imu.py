"""`srt-station sim imu`: run the simulated IMU alone on a pty or a TCP port."""

from __future__ import annotations

import argparse
import os
import signal
import threading
import time
from typing import TYPE_CHECKING

from station.cli import CommandError
from station.commands.imu import add_device_options, device_settings

if TYPE_CHECKING:
    from station.sim.imu_device import Link, SampleSource

GRADES = ("navigation", "tactical", "mems", "perfect")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("imu", help="simulated IMU on a pseudo-terminal or TCP port")
    p.add_argument(
        "--port", default="pty",
        help="'pty' (a new pseudo-terminal), a path (a pty with a stable symlink there), "
             "or tcp:PORT / socket://127.0.0.1:PORT for a TCP server (default pty)",
    )
    add_device_options(p)
    p.add_argument("--latency-us", type=float, default=480.0,
                   help="STIM300 latency field, us (default 480)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second (default 1)")
    p.add_argument("--grade", choices=GRADES, default="tactical",
                   help="sensor grade of the simulated unit (default tactical)")
    p.add_argument("--seed", type=int, default=1, help="random seed of unit and noise")
    p.add_argument("--latitude", type=float, default=45.0, help="site latitude, deg")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop after this many wall seconds (default: until Ctrl-C)")
    p.set_defaults(func=_run)


def _link(port: str) -> Link:
    from station.sim.imu_device import PtyLink, TcpLink

    if port == "pty":
        return PtyLink()
    for prefix in ("tcp:", "socket://127.0.0.1:", "socket://localhost:"):
        if port.startswith(prefix):
            try:
                return TcpLink(int(port.removeprefix(prefix)))
            except ValueError:
                raise CommandError(f"--port {port!r}: the TCP port must be a number") from None
    if port.startswith("socket://"):
        raise CommandError(f"--port {port!r}: the simulator listens on 127.0.0.1 only")
    if os.path.exists(port) and not os.path.islink(port):
        raise CommandError(f"--port {port!r} exists and is not a symlink: choose a new path")
    return PtyLink(symlink=port)


def _source(args: argparse.Namespace) -> tuple[SampleSource, str]:
    """A stationary unit on a stationary fixture from the physics model."""
    from station.sim.physics import FixtureTruth, NoiseModel, PhysicsModel, grade, random_unit
    from station.sim.physics.imu_model import ImuErrors
    from station.srt.earth import Site

    site = Site(latitude_deg=args.latitude)
    if args.grade == "perfect":
        unit, noise = ImuErrors.perfect(), None
    else:
        unit = random_unit(args.grade, args.seed)
        noise: NoiseModel | None = grade(args.grade).noise
    model = PhysicsModel(site, unit, noise, FixtureTruth.for_site(site), args.rate, args.seed)
    return model, f"{args.grade} unit at rest on the simulated fixture, latitude {args.latitude}"


def _run(args: argparse.Namespace) -> int:
    from station.sim.imu_device import SimulatedImu, StationarySource

    if not args.rate > 0 or not args.speed > 0:
        raise CommandError("--rate and --speed must be positive")
    device = device_settings(args, "sim")
    try:
        source, what = _source(args)
    except ImportError:
        source, what = StationarySource(args.rate), "stationary unit (no physics model)"
    sim = SimulatedImu(source, _link(args.port), device, speed=args.speed, seed=args.seed,
                       latency_us=args.latency_us)
    try:
        address = sim.start()
    except OSError as e:
        raise CommandError(f"cannot open {args.port}: {e}") from e
    target = getattr(sim.link, "slave_path", None)
    where = f"{address} (-> {target})" if target and target != address else address
    print(f"simulated {args.codec} IMU, {args.rate:g} Hz x{args.speed:g}, {what}", flush=True)
    print(f"connect to: {where}", flush=True)
    extra = "".join(f" --{name.replace('_', '-')} {getattr(args, name)}" for name, default in (
        ("gyro_output", "increment"), ("accel_output", "increment"), ("accel_range", 10),
        ("termination", "none")) if getattr(args, name) != default)
    print(f"  e.g. srt-station imu monitor --port {address} --codec {args.codec} "
          f"--rate {args.rate:g}{extra}", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    start = time.monotonic()
    try:
        while not done.wait(0.2):
            if sim.error is not None:
                raise CommandError(f"simulated IMU failed: {sim.error}")
            if args.seconds is not None and time.monotonic() - start >= args.seconds:
                break
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    c = sim.counts
    print(f"sent {c.sent} packets ({c.unsent} not sent: nobody listening)", flush=True)
    return 0
