"""`srt-station` entry point: builds the argument parser, importing only what it needs.

`COMMANDS` names every subcommand, its module and its line in `srt-station --help`. Only
the module of the command being run is imported (its `register(parser)` adds the
command's options and sets `func`); the others appear in the listing by name and summary
alone. Each module imports its heavy dependencies (numpy, the web stack, pymodbus, ...)
inside `func`, so that `--help` and light commands start quickly (docs/architecture.md).
`func(args)` returns the process exit code. Errors meant for the user are raised as
`CommandError` and printed as one line, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from station import __version__

#: (name, module, summary) of every subcommand, in the order of `srt-station --help`.
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("simulate", "station.commands.simulate",
     "simulate an SRT run of one unit and write its recording (.npz)"),
    ("process", "station.commands.process", "calibrate from a recording (.npz) offline"),
    ("design", "station.commands.design", "predict the accuracy of a test plan before running it"),
    ("imu", "station.commands.imu", "IMU serial link tools (monitor)"),
    ("fixture", "station.commands.fixture",
     "read, drive or commission the two-axis fixture over Modbus "
     "(status, home, move, stop, reset, check)"),
    ("sim", "station.commands.sim",
     "run a simulated device (fixture over Modbus, IMU on a serial port)"),
    ("calibrate", "station.commands.calibrate", "calibrate one unit (simulated or real hardware)"),
    ("db", "station.commands.db",
     "database: schema upgrade and status, export or re-process a stored run"),
    ("serve", "station.commands.serve", "start the web station (add --sim for simulated hardware)"),
    ("user", "station.commands.user", "add and manage station users (operator, engineer, admin)"),
    ("token", "station.commands.token", "create, list and revoke API tokens for the MES"),
    ("push", "station.commands.push", "deliver every pending run to the fleet server once"),
    ("fleet", "station.commands.fleet",
     "the fleet server on PostgreSQL: serve, tokens, re-processing jobs and workers"),
)


#: Exit code when stdout's reader has gone (`| head`): 128 + SIGPIPE, as the shell reports.
EXIT_BROKEN_PIPE = 141


class CommandError(Exception):
    """A failure to report to the user as one line on stderr, with exit code `code`."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The `srt-station` parser. The options of a command are added only for the command
    named in `argv` (all of them when `argv` is None, e.g. for documentation)."""
    parser = argparse.ArgumentParser(
        prog="srt-station",
        description="IMU calibration station (improved Strapdown Rotation Test).",
    )
    parser.add_argument("--version", action="version", version=f"srt-station {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = None if argv is None else _command_in(argv)
    for name, module, summary in COMMANDS:
        p = sub.add_parser(name, help=summary, description=summary)
        if argv is None or name == chosen:
            importlib.import_module(module).register(p)
    return parser


def _command_in(argv: list[str]) -> str | None:
    """The subcommand argv names: its first word that is not an option (the top level has
    no option that takes a value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe is found here, not at the interpreter's exit
        return code
    except BrokenPipeError:
        # The reader of stdout has gone (`srt-station design | head`): nothing more can be
        # said there. Quiet, like any Unix tool killed by SIGPIPE, and its exit code.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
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
