"""`srt-station sim fixture|imu`: run one simulator alone against real station software."""

from __future__ import annotations

import argparse

from station.commands import sim_fixture, sim_imu


def register(p: argparse.ArgumentParser) -> None:
    sims = p.add_subparsers(dest="sim_command", metavar="DEVICE", required=True)
    sim_fixture.register(sims)
    sim_imu.register(sims)
