"""`srt-station db upgrade|status|export|reprocess|backup|restore|prune`: the station database.

`upgrade` applies the schema migrations and then converts raw data still in the first
format (station.store.repack), run by run: interrupted, it goes on where it stopped when
run again. `backup` copies the database while the station runs; `restore` puts a backup
in place on a stopped station (station.store.backup); both check the copy first. `prune`
removes the raw data of old ended runs that the fleet holds (station.store.prune)."""

from __future__ import annotations

import argparse
import json
import sys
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
    bk = cmds.add_parser("backup", help="copy the database while the station runs, checked")
    bk.add_argument("--out", required=True, help="backup file to write (replaced if present)")
    bk.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    bk.add_argument("--json", action="store_true", help="print the result as JSON")
    bk.set_defaults(func=_backup)
    rs = cmds.add_parser("restore", help="put a backup in place of the database (station "
                         "stopped); the database it replaces is kept beside it")
    rs.add_argument("file", help="the backup file")
    rs.add_argument("--db", default=DEFAULT_DB, help=f"database file (default {DEFAULT_DB})")
    rs.add_argument("--json", action="store_true", help="print the result as JSON")
    rs.set_defaults(func=_restore)

    pr = cmds.add_parser("prune", help="remove the raw data of old ended runs the fleet holds")
    pr.add_argument("--raw-before", required=True, metavar="DATE",
                    help="runs that ended before DATE (YYYY-MM-DD, UTC)")
    pr.add_argument("--config", default=None,
                    help="station config (TOML): its database and [fleet] url, token")
    pr.add_argument("--db", default=None, help=f"database file (default: the config's, or "
                    f"{DEFAULT_DB})")
    pr.add_argument("--fleet-url", default=None, help="the fleet server (default: the "
                    "config's [fleet] url)")
    pr.add_argument("--fleet-token", default=None, help="this station's push token "
                    "(default: the config's [fleet] token, or $SRT_FLEET_TOKEN)")
    pr.add_argument("--force", action="store_true",
                    help="also remove raw data the fleet does not hold (asks first)")
    pr.add_argument("--yes", action="store_true", help="with --force: do not ask")
    pr.add_argument("--json", action="store_true", help="print the result as JSON")
    pr.set_defaults(func=_prune)


def _upgrade(args: argparse.Namespace) -> int:
    from station.store import Database, SchemaError
    from station.store.backup import holders
    from station.store.repack import Report

    Path(args.db).parent.mkdir(parents=True, exist_ok=True)  # upgrade creates the database
    # Asked before this process opens it (see `holders`): a running station keeps its
    # database open, and the conversion's VACUUM would hold its writes for the whole file.
    in_use = Path(args.db).exists() and holders(Path(args.db))
    try:
        with Database(args.db) as db:
            applied = db.migrate()
            version = db.schema_version()
            report = Report() if in_use else _repack(db, quiet=args.json)
            if in_use and _first_format_runs_of(db):
                print(f"srt-station db: {args.db} is open in another process (the station?): "
                      "its raw data are converted when it is stopped and `srt-station db "
                      "upgrade` runs again", file=sys.stderr)
    except SchemaError as e:
        raise CommandError(str(e)) from e
    if args.json:
        print(json.dumps({"db": args.db, "applied": applied, "schema_version": version,
                          "raw_data": vars(report)}))
    elif applied:
        print(f"{args.db}: applied {', '.join(f'{v:04d}' for v in applied)}; "
              f"schema version {version}")
    else:
        print(f"{args.db}: up to date at schema version {version}")
    if report.chunks and not args.json:
        print(f"{args.db}: raw data of {report.runs} runs stored once ({report.chunks} chunks, "
              f"each run's recording SHA-256 unchanged); {report.bytes_before / 1e6:.1f} MB "
              f"-> {report.bytes_after / 1e6:.1f} MB")
    if report.kept and not args.json:
        print(f"{args.db}: {report.kept} chunks kept as they were (no IMU setting decodes "
              "their packets to their arrays exactly); they stay readable")
    if report.failed:
        raise CommandError("; ".join(report.failed))
    return 0


def _repack(db: Database, *, quiet: bool):  # -> repack.Report
    from station.progress import Progress
    from station.store import repack

    with db.read() as conn:
        runs, samples = repack.pending(conn)
    if not runs:
        return repack.Report()
    with Progress(f"storing the raw data of {len(runs)} runs once", samples,
                  enabled=not quiet) as bar:
        return repack.repack(db, on_samples=lambda n: bar.update(bar.done + n))


def _status(args: argparse.Namespace) -> int:
    from station.store import Database, SchemaError, migrate

    if not Path(args.db).exists():
        raise CommandError(f"database {args.db} does not exist: run `srt-station db upgrade`")
    try:
        with Database(args.db) as db, db.read() as conn:
            st = migrate.status(conn)
    except (SchemaError, migrate.MigrationError) as e:
        raise CommandError(str(e)) from e
    repack_runs = _first_format_runs(args.db) if not st.pending else []
    space = _usage(args.db) if not st.pending else None
    if args.json:
        print(json.dumps({
            "db": args.db, "schema_version": st.current, "latest": st.latest,
            "applied": st.applied, "pending": st.pending,
            "newer_than_code": st.newer_than_code, "edited": st.edited,
            "first_format_runs": repack_runs,
            "disk": space.as_dict() if space is not None else None,
        }))
    else:
        print(f"{args.db}: {st.describe()}")
        if space is not None:
            print(f"{args.db}: disk {space.describe()}")
        if repack_runs:
            print(f"{args.db}: {len(repack_runs)} runs hold raw data in the first format "
                  "(twice the space): run `srt-station db upgrade` to store them once")
    return 1 if (st.pending or st.newer_than_code or st.edited or repack_runs) else 0


def _usage(path: str):  # -> disk.Usage
    from station.store import Database, disk

    with Database(path) as db:
        return disk.usage(db)


def _first_format_runs(path: str) -> list[int]:
    from station.store import Database

    with Database(path) as db:
        return _first_format_runs_of(db)


def _first_format_runs_of(db: Database) -> list[int]:
    from station.store import repack

    with db.read() as conn:
        return repack.pending(conn)[0]


def _backup(args: argparse.Namespace) -> int:
    from station.progress import Progress
    from station.store.backup import BackupError, backup

    if not Path(args.db).exists():
        raise CommandError(f"database {args.db} does not exist")
    with Progress(f"backing up {args.db}", 1.0, enabled=not args.json) as bar:
        try:
            result = backup(args.db, args.out,
                            on_progress=lambda done, total: bar.update(done / max(total, 1)))
        except BackupError as e:
            raise CommandError(str(e)) from e
    _print_copy(args, "backup", result)
    return 0


def _restore(args: argparse.Namespace) -> int:
    from station.store.backup import BackupError, restore

    try:
        result = restore(args.file, args.db)
    except BackupError as e:
        raise CommandError(str(e)) from e
    _print_copy(args, "restore", result)
    return 0


def _print_copy(args: argparse.Namespace, what: str, result) -> None:  # backup.Result
    c = result.check
    if args.json:
        print(json.dumps({"db": args.db, what: result.path, "bytes": result.bytes,
                          "seconds": round(result.seconds, 3), "replaced": result.replaced,
                          "check": c.as_dict()}))
        return
    digest = ("no run with raw data to compare" if c.run_id is None else
              f"run {c.run_id}'s recording SHA-256 {c.sha256[:16]}... equal")
    print(f"{what} {result.path} done: {result.bytes / 1e6:.1f} MB in {result.seconds:.1f} s; "
          f"checked: integrity ok, {c.runs} runs, {digest}")
    if result.replaced:
        print(f"the database it replaced is kept as {result.replaced}")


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


def _prune(args: argparse.Namespace) -> int:
    import datetime as dt

    from station.commands.push import fleet_target
    from station.mes.fleet import FleetUnavailable
    from station.mes.retention import confirmed
    from station.store import disk
    from station.store import prune as prune_store

    config, url, token = fleet_target(args)
    try:
        before = dt.date.fromisoformat(args.raw_before).isoformat()
    except ValueError:
        raise CommandError(f"--raw-before {args.raw_before!r} is not a date: give YYYY-MM-DD "
                           "(UTC); runs that ended before it are pruned") from None
    path = args.db or (str(config.database) if config else DEFAULT_DB)
    if url and not token:
        raise CommandError("a fleet url but no push token: give --fleet-token or set [fleet] "
                           "token")
    db = _open_existing(path)
    try:
        runs = prune_store.candidates(db, before)
        held: dict[int, str] = {}
        if url and token:
            try:
                held = confirmed(runs, url, token)
            except FleetUnavailable as e:
                raise CommandError(f"{e}: nothing pruned; try again when the fleet "
                                   "answers") from e
        unconfirmed = [c for c in runs if c.run_id not in held]
        chosen = [c for c in runs if c.run_id in held]
        if args.force and unconfirmed:
            why = "no fleet configured" if not url else "the fleet holds no copy of that digest"
            print(f"--force removes the raw data of {len(unconfirmed)} runs that no fleet "
                  f"holds ({why}): " + ", ".join(f"run {c.run_id} ({c.serial})"
                                                 for c in unconfirmed), file=sys.stderr)
            print("Their records, coefficient sets, verdicts, events and certificates stay, "
                  "but their recordings cannot be downloaded, exported or re-processed "
                  "again, here or anywhere.", file=sys.stderr)
            if not args.yes:
                if not sys.stdin.isatty():
                    raise CommandError("--force without --yes needs an answer: run it in a "
                                       "terminal, or add --yes")
                answer = input("Remove them? Type yes: ").strip().lower()
                if answer != "yes":
                    raise CommandError("nothing pruned")
            chosen = runs
        size_before = Path(path).stat().st_size
        for c in chosen:
            prune_store.prune_run(db, c, fleet_url=url if c.run_id in held else None,
                                  fleet_sha256=held.get(c.run_id))
        if chosen:
            db.vacuum()
        size_after = Path(path).stat().st_size
        kept = [c.run_id for c in runs if c not in chosen]
    finally:
        db.close()
    result = {"db": path, "raw_before": before, "pruned": [c.run_id for c in chosen],
              "held_by_fleet": sorted(held), "forced": [c.run_id for c in chosen
                                                        if c.run_id not in held],
              "kept": kept, "bytes_before": size_before, "bytes_after": size_after}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{path}: raw data of {len(chosen)} runs ended before {before} pruned "
              f"({len(held)} held by the fleet); {len(kept)} kept without a copy the fleet "
              f"holds (--force to remove them); {disk.human(size_before)} -> "
              f"{disk.human(size_after)}")
    return 0
