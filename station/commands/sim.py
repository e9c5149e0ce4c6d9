"""`srt-station sim fixture|imu`: run one simulator alone against real station software."""

from __future__ import annotations

import argparse
import importlib


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", help="run a simulated device (fixture over Modbus, IMU on a serial port)"
    )
    sims = p.add_subparsers(dest="sim_command", metavar="DEVICE", required=True)
    for name in ("station.commands.sim_fixture", "station.commands.sim_imu"):
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        module.register(sims)
