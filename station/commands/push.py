"""`srt-station push`: deliver every pending run to the fleet server once, then exit.

    srt-station push --config station.toml                     # [fleet] url and token
    srt-station push --db var/station.db --fleet-url URL --fleet-token T

For cron and for tests; `serve` delivers continuously by itself. Ended runs without a
fleet delivery are queued first (so the first push back-fills the station's whole history),
then each pending one is sent, back-off or not, with a progress bar and a summary. Exit
status: 0 when nothing is left pending and nothing was refused, 1 otherwise (the fleet
could not be reached, or refused runs: see the summary and the admin outbox page).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
from pathlib import Path
from typing import Any

from station.cli import CommandError

TOKEN_ENV = "SRT_FLEET_TOKEN"


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="station config (TOML) with [fleet] url, token")
    p.add_argument("--db", default=None, help="station database (default: the config's)")
    p.add_argument("--fleet-url", default=None, help="the fleet server, e.g. http://fleet:8100")
    p.add_argument("--fleet-token", default=None,
                   help=f"this station's push token (default ${TOKEN_ENV})")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_push)


def fleet_target(args: argparse.Namespace) -> tuple[Any, str | None, str | None]:
    """(the station config of --config or None, the fleet url, the push token): each from
    its option, else the config's [fleet], the token else $SRT_FLEET_TOKEN (`push` and
    `db prune`)."""
    from station.config import ConfigError, load_station_config

    config = None
    if args.config:
        try:
            config = load_station_config(args.config)
        except (ConfigError, OSError) as e:
            raise CommandError(str(e)) from e
    url = args.fleet_url or (config.fleet_url if config else None)
    token = args.fleet_token or (config.fleet_token if config else None) or os.environ.get(
        TOKEN_ENV)
    return config, url, token


def _push(args: argparse.Namespace) -> int:
    from station.store import SchemaError, open_database

    config, url, token = fleet_target(args)
    db_path = Path(args.db) if args.db else (config.database if config else None)
    if db_path is None:
        raise CommandError("give --config station.toml, or --db DB with --fleet-url URL and "
                           "--fleet-token TOKEN")
    if not url:
        raise CommandError("no fleet server: set [fleet] url in the station config or give "
                           "--fleet-url")
    if not token:
        raise CommandError("no push token: set [fleet] token in the station config, give "
                           f"--fleet-token or set ${TOKEN_ENV}")
    if not db_path.is_file():
        raise CommandError(f"station database {db_path} not found")
    try:
        db = open_database(db_path)
    except SchemaError as e:
        raise CommandError(str(e)) from e
    try:
        summary = asyncio.run(_deliver(db, url, token, quiet=args.json))
    finally:
        db.close()
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return 0 if summary["pending"] == 0 and not summary["refused"] else 1


async def _deliver(db, url: str, token: str, *, quiet: bool) -> dict:
    from station.mes import fleet
    from station.progress import Progress

    queued = await asyncio.to_thread(fleet.queue_ended_runs, db, None)
    total = await asyncio.to_thread(fleet.pending_count, db)
    pusher = fleet.fleet_pusher(db, url, token)
    counts = {"new": 0, "already": 0, "refused": 0}
    refused: list[str] = []
    problem: str | None = None
    with Progress("pushing", total, enabled=not quiet) as bar:

        def seen(row, attempt) -> None:
            nonlocal problem
            what = fleet.describe_payload(row)
            if attempt.result == "delivered":
                counts["already" if attempt.detail == "HTTP 200" else "new"] += 1
            elif attempt.result == "failed":
                counts["refused"] += 1
                refused.append(f"{what}: {attempt.detail}")
            else:
                problem = attempt.detail
            bar.update(counts["new"] + counts["already"] + counts["refused"], what)

        await pusher.drain(seen)
    return {
        "fleet": url, "queued": queued, "delivered": counts["new"] + counts["already"],
        "new": counts["new"], "already_stored": counts["already"],
        "refused": refused, "pending": await asyncio.to_thread(fleet.pending_count, db),
        "problem": problem,
    }


def _print_summary(s: dict) -> None:
    if s["queued"]:
        print(f"queued {s['queued']} ended run(s) not yet sent to the fleet")
    print(f"{s['delivered']} run(s) delivered to {s['fleet']} ({s['new']} new, "
          f"{s['already_stored']} already stored there), {len(s['refused'])} refused, "
          f"{s['pending']} still pending")
    for r in s["refused"]:
        print(f"  refused: {r}")
    if s["problem"]:
        print(f"stopped: {s['problem']}")
        print("the pending runs are kept: run `srt-station push` again (or let `serve` "
              "deliver them)")
