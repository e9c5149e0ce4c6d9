"""`srt-station` entry point: builds the argument parser from the command modules.

Each module in station.commands registers its own subcommands and sets `func` on its
parser; `func(args)` returns the process exit code. Errors meant for the user are raised
as `CommandError` and printed as one line, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from station import __version__

# Order is the order of `srt-station --help`.
COMMAND_MODULES = (
    "station.commands.simulate",
    "station.commands.process",
    "station.commands.design",
    "station.commands.imu",
    "station.commands.fixture",
    "station.commands.sim",
    "station.commands.calibrate",
    "station.commands.db",
    "station.commands.serve",
    "station.commands.user",
    "station.commands.token",
    "station.commands.push",
    "station.commands.fleet",
)


class CommandError(Exception):
    """A failure to report to the user as one line on stderr, with exit code `code`."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="srt-station",
        description="IMU calibration station (improved Strapdown Rotation Test).",
    )
    parser.add_argument("--version", action="version", version=f"srt-station {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CommandError as e:
        print(f"srt-station {args.command}: {e}", file=sys.stderr)
        return e.code
    except KeyboardInterrupt:
        print(f"srt-station {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Run through the imported module, so that `python -m station.cli` and the commands
    # share one CommandError class (as `__main__` this file would define a second one).
    from station import cli

    sys.exit(cli.main())
