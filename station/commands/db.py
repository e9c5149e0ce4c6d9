"""`srt-station db upgrade|status`: apply or show the database schema migrations."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from station.cli import CommandError
from station.store import SchemaError, migrate
from station.store.db import Database

DEFAULT_DB = "var/station.db"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("db", help="database schema: upgrade, status")
    cmds = p.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    up = cmds.add_parser("upgrade", help="apply pending migrations (creates the database)")
    up.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    up.add_argument("--json", action="store_true", help="print the result as JSON")
    up.set_defaults(func=_upgrade)
    st = cmds.add_parser("status", help="show applied and pending migrations")
    st.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    st.add_argument("--json", action="store_true", help="print the result as JSON")
    st.set_defaults(func=_status)


def _upgrade(args: argparse.Namespace) -> int:
    try:
        with Database(args.db) as db:
            applied = db.migrate()
            version = db.schema_version()
    except SchemaError as e:
        raise CommandError(str(e)) from e
    if args.json:
        print(json.dumps({"db": args.db, "applied": applied, "schema_version": version}))
    elif applied:
        print(f"{args.db}: applied {', '.join(f'{v:04d}' for v in applied)}; "
              f"schema version {version}")
    else:
        print(f"{args.db}: up to date at schema version {version}")
    return 0


def _status(args: argparse.Namespace) -> int:
    if not Path(args.db).exists():
        raise CommandError(f"database {args.db} does not exist: run `srt-station db upgrade`")
    try:
        with Database(args.db) as db, db.read() as conn:
            st = migrate.status(conn)
    except (SchemaError, migrate.MigrationError) as e:
        raise CommandError(str(e)) from e
    if args.json:
        print(json.dumps({
            "db": args.db, "schema_version": st.current, "latest": st.latest,
            "applied": st.applied, "pending": st.pending,
            "newer_than_code": st.newer_than_code, "edited": st.edited,
        }))
    else:
        print(f"{args.db}: {st.describe()}")
    return 1 if (st.pending or st.newer_than_code or st.edited) else 0
