"""`srt-station db upgrade|status`: apply or show the database schema migrations."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from station.cli import CommandError

if TYPE_CHECKING:
    from station.store.db import Database

DEFAULT_DB = "var/station.db"


def register(p: argparse.ArgumentParser) -> None:
    cmds = p.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    up = cmds.add_parser("upgrade", help="apply pending migrations (creates the database)")
    up.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    up.add_argument("--json", action="store_true", help="print the result as JSON")
    up.set_defaults(func=_upgrade)
    st = cmds.add_parser("status", help="show applied and pending migrations")
    st.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    st.add_argument("--json", action="store_true", help="print the result as JSON")
    st.set_defaults(func=_status)
    ex = cmds.add_parser("export", help="write a stored run's raw data as a recording (.npz)")
    ex.add_argument("run_id", type=int, help="the run's id")
    ex.add_argument("--out", required=True, help="recording file to write (.npz)")
    ex.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    ex.set_defaults(func=_export)
    rp = cmds.add_parser("reprocess", help="solve a stored run again from its raw data")
    rp.add_argument("run_id", type=int, help="the run's id")
    rp.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    rp.add_argument("--json", action="store_true", help="print the result as JSON")
    rp.set_defaults(func=_reprocess)


def _upgrade(args: argparse.Namespace) -> int:
    from station.store import Database, SchemaError

    Path(args.db).parent.mkdir(parents=True, exist_ok=True)  # upgrade creates the database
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
    from station.store import Database, SchemaError, migrate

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


def _open_existing(path: str) -> Database:
    if not Path(path).exists():
        raise CommandError(f"database {path} does not exist")
    from station.store import SchemaError, open_database

    try:
        return open_database(path, upgrade=False)
    except SchemaError as e:
        raise CommandError(str(e)) from e


def _export(args: argparse.Namespace) -> int:
    from station.recording import save_recording
    from station.store.stored_run import StoredRunError, read_stored_run

    with _open_existing(args.db) as db:
        try:
            rec = read_stored_run(db, args.run_id).recording()
        except StoredRunError as e:
            raise CommandError(str(e)) from e
    save_recording(args.out, rec)
    print(f"run {args.run_id}: {len(rec.sequences)} sequences written to {args.out}")
    return 0


def _reprocess(args: argparse.Namespace) -> int:
    from station.runner.reprocess import ReprocessError, reprocess_run
    from station.store import runs as runs_store

    with _open_existing(args.db) as db:
        try:
            new = reprocess_run(db, args.run_id)
        except ReprocessError as e:
            raise CommandError(str(e)) from e
        original = runs_store.solved_verdicts(db, args.run_id)
    if args.json:
        out = new.result.as_dict()
        out["verdicts"] = new.verdicts.as_dict()
        out["passed"] = new.verdicts.passed
        out["original_verdicts"] = None if original is None else original.as_dict()
        print(json.dumps(out, default=float))
        return 0
    verdict = "PASS" if new.verdicts.passed else "FAIL"
    print(f"run {args.run_id} re-processed with its profile {new.profile.name} "
          f"v{new.profile.version}: {new.result.iterations} iterations, residual "
          f"{new.result.residual_rms_mps2:.3g} m/s^2 RMS; {verdict} against its limits")
    for p in new.verdicts.parameters:
        sig = "not observable" if p.sigma is None else f"+/- {p.display(p.sigma):.3f}"
        was = original.get(p.name) if original is not None else None
        before = f" (stored: {was.verdict})" if was is not None else ""
        print(f"  {p.name:5s} {p.display(p.value) or 0.0:12.3f} {sig} {p.display_unit}  "
              f"{p.verdict}{before}")
    for reason in new.verdicts.reasons:
        print(f"  - {reason}")
    return 0
