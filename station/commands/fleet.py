"""`srt-station fleet ...`: the fleet server on PostgreSQL and its tools.

    fleet serve     --database URL [--host --port --behind-tls]  the server: pushes, API, pages
    fleet db        status|upgrade --database URL      the fleet schema (migrations/fleet)
    fleet token     create NAME --scope push|read | list | revoke ID|NAME
    fleet user      create NAME --role engineer|admin | list   logins to the fleet's pages
    fleet reprocess --model M [--since DATE] [--profile FILE] [--no-wait] | --watch BATCH
    fleet worker    [--name NAME] [--exit-when-idle]    process re-processing jobs

The database URL comes from --database or $SRT_FLEET_DATABASE (which keeps a password
out of the process list). Heavy imports happen inside the commands.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from station.cli import CommandError
from station.store.users import ROLES

DATABASE_ENV = "SRT_FLEET_DATABASE"


def register(p: argparse.ArgumentParser) -> None:
    cmds = p.add_subparsers(dest="fleet_command", metavar="ACTION", required=True)

    def database(q: argparse.ArgumentParser) -> None:
        q.add_argument("--database", default=None, metavar="URL",
                       help=f"postgresql://USER@HOST[:PORT]/DBNAME (default ${DATABASE_ENV})")

    s = cmds.add_parser("serve", help="serve the fleet: stations push runs, clients read")
    database(s)
    s.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    s.add_argument("--port", type=int, default=8100, help="port (default 8100; 0: any free)")
    s.add_argument("--pool-size", type=int, default=10,
                   help="most database connections at once, per process (default 10)")
    s.add_argument("--processes", type=int, default=1,
                   help="server processes sharing the port, one core each (default 1)")
    s.add_argument("--behind-tls", action="store_true",
                   help="behind a TLS reverse proxy: Secure session cookies and HSTS")
    s.add_argument("--trusted-proxy", action="append", default=[], metavar="ADDR",
                   help="a proxy whose X-Forwarded-For is believed (the login limits "
                        "count per client address); repeatable")
    s.add_argument("--request-timeout", type=float, default=None, metavar="S",
                   help="seconds a client may take to send a request's headers and body; a "
                        "slower one is dropped (default 30)")
    s.set_defaults(func=_serve)

    d = cmds.add_parser("db", help="the fleet database schema: status or upgrade")
    d.add_argument("db_action", choices=("status", "upgrade"))
    database(d)
    d.set_defaults(func=_db)

    t = cmds.add_parser("token", help="create, list and revoke fleet tokens")
    tcmds = t.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    c = tcmds.add_parser("create", help="create a token and print it once")
    c.add_argument("name", help="push: the station's name (its runs are recorded under it); "
                                "read: who uses it, e.g. mes-line-3")
    c.add_argument("--scope", required=True, choices=("push", "read"),
                   help="push (a station) or read (the MES, API clients)")
    c.add_argument("--created-by", default=None, help="who asked for it (for the record)")
    database(c)
    c.add_argument("--json", action="store_true", help="print JSON (with a `token` key)")
    c.set_defaults(func=_token_create)
    ls = tcmds.add_parser("list", help="list tokens (never their secrets)")
    database(ls)
    ls.add_argument("--json", action="store_true", help="print JSON")
    ls.set_defaults(func=_token_list)
    r = tcmds.add_parser("revoke", help="revoke a token at once")
    r.add_argument("token", metavar="ID|NAME", help="token id (see `fleet token list`) or name")
    database(r)
    r.add_argument("--json", action="store_true", help="print JSON")
    r.set_defaults(func=_token_revoke)

    u = cmds.add_parser("user", help="logins to the fleet's pages: create and list users")
    ucmds = u.add_subparsers(dest="user_command", metavar="ACTION", required=True)
    uc = ucmds.add_parser("create", help="create a user; the password is read from stdin")
    uc.add_argument("name")
    uc.add_argument("--role", required=True, choices=ROLES,
                    help="engineer: the fleet's pages; (operator: no page of the fleet)")
    database(uc)
    uc.set_defaults(func=_user_create)
    ul = ucmds.add_parser("list", help="list users (never their passwords)")
    database(ul)
    ul.set_defaults(func=_user_list)

    rp = cmds.add_parser("reprocess", help="queue re-processing of stored runs and follow it")
    rp.add_argument("--model", default=None, help="the units' model whose runs to re-process")
    rp.add_argument("--since", default=None, metavar="DATE",
                    help="only runs started on or after DATE (YYYY-MM-DD, UTC, or ISO-8601)")
    rp.add_argument("--profile", default=None, metavar="FILE",
                    help="product profile (TOML) to re-process with (default: each run's own)")
    rp.add_argument("--max-attempts", type=int, default=3,
                    help="claims of a job before it is given up (a worker killed each time)")
    rp.add_argument("--no-wait", action="store_true", help="queue and exit")
    rp.add_argument("--watch", type=int, default=None, metavar="BATCH",
                    help="follow an already queued batch instead of queueing one")
    database(rp)
    rp.add_argument("--json", action="store_true", help="print the summary as JSON")
    rp.set_defaults(func=_reprocess)

    w = cmds.add_parser("worker", help="process re-processing jobs (run any number, anywhere)")
    database(w)
    w.add_argument("--name", default=None, help="how the jobs name this worker (host:pid)")
    w.add_argument("--lease-s", type=float, default=60.0,
                   help="a job not renewed for this long is taken for lost (default 60 s)")
    w.add_argument("--poll-s", type=float, default=2.0,
                   help="how often an idle worker looks for jobs (default 2 s)")
    w.add_argument("--exit-when-idle", action="store_true",
                   help="exit once every job is done or failed instead of waiting for more")
    w.set_defaults(func=_worker)


def database_url(args: argparse.Namespace) -> str:
    url = args.database or os.environ.get(DATABASE_ENV)
    if not url:
        raise CommandError(f"give --database postgresql://USER@HOST/DBNAME (or set "
                           f"${DATABASE_ENV})")
    return url


def open_db(args: argparse.Namespace, *, max_size: int = 2, upgrade: bool = True) -> Any:
    from fleet.db import FleetDbError, open_fleet

    try:
        return open_fleet(database_url(args), max_size=max_size, upgrade=upgrade)
    except FleetDbError as e:
        raise CommandError(str(e)) from e


# -- serve ------------------------------------------------------------------------------


def _serve(args: argparse.Namespace) -> int:
    from fleet.db import redact
    from fleet.server import serve_fleet

    if args.pool_size < 1:
        raise CommandError(f"--pool-size must be at least 1, got {args.pool_size}")
    if args.processes < 1:
        raise CommandError(f"--processes must be at least 1, got {args.processes}")
    timeout = {} if args.request_timeout is None else {"request_timeout_s": args.request_timeout}
    if timeout and not args.request_timeout > 0:
        raise CommandError(f"--request-timeout must be a number of seconds > 0, got "
                           f"{args.request_timeout:g}")
    from app.middleware.peer import parse_networks

    try:
        parse_networks(args.trusted_proxy)
    except ValueError as e:
        raise CommandError(f"--trusted-proxy: {e}; give an address or network such as "
                           "127.0.0.1 or 10.0.0.0/24") from e
    if args.processes > 1:
        from fleet.server import serve_fleet_processes

        if args.port == 0:
            raise CommandError("--processes above 1 needs a fixed --port")
        open_db(args, max_size=1).close()  # migrations once, before the processes start
        print(f"SRT fleet server at http://{args.host}:{args.port}/ ({args.processes} "
              f"processes; database {redact(database_url(args))})", flush=True)
        serve_fleet_processes(database_url(args), args.host, args.port, args.processes,
                              args.pool_size, behind_tls=args.behind_tls,
                              trusted_proxies=tuple(args.trusted_proxy),
                              **timeout)
        return 0
    db = open_db(args, max_size=args.pool_size)

    def ready(port: int) -> None:
        print(f"SRT fleet server at http://{args.host}:{port}/ (database "
              f"{redact(db.url)})", flush=True)
        if args.host not in ("127.0.0.1", "localhost", "::1"):
            print(f"listening on {args.host}: reachable from the network; stations need a "
                  "push token each (`srt-station fleet token create NAME --scope push`)",
                  flush=True)
        print("Stop with Ctrl-C.", flush=True)

    try:
        serve_fleet(db, args.host, args.port, on_ready=ready, behind_tls=args.behind_tls,
                    trusted_proxies=tuple(args.trusted_proxy),
                    **timeout)
    except OSError as e:
        raise CommandError(f"cannot serve on {args.host}:{args.port}: {e}") from e
    finally:
        db.close()
    return 0


# -- users ------------------------------------------------------------------------------


def _user_create(args: argparse.Namespace) -> int:
    from fleet.users import UserError, create_user
    from station.commands.user import read_password

    password = read_password()
    with open_db(args) as db, db.connection() as conn:
        try:
            user = create_user(conn, args.name, args.role, password)
        except UserError as e:
            raise CommandError(str(e)) from e
    print(f"fleet user {user.name!r} ({user.role}) created: log in at the fleet server's "
          "/login", file=sys.stderr, flush=True)
    return 0


def _user_list(args: argparse.Namespace) -> int:
    from fleet.users import list_users

    with open_db(args) as db, db.connection() as conn:
        users = list_users(conn)
    for u in users:
        print(f"{u.name}\t{u.role}\t{'disabled' if u.disabled else 'enabled'}\t"
              f"last login {u.last_login_at or 'never'}")
    return 0


# -- db ---------------------------------------------------------------------------------


def _db(args: argparse.Namespace) -> int:
    from fleet import migrate
    from fleet.db import FleetDatabase, FleetDbError, redact

    url = database_url(args)
    try:
        db = FleetDatabase(url, max_size=1)
    except FleetDbError as e:
        raise CommandError(str(e)) from e
    try:
        with db.connection() as conn:
            try:
                if args.db_action == "upgrade":
                    done = migrate.apply(conn)
                    print(f"applied {', '.join(f'{v:04d}' for v in done)}" if done
                          else "nothing to apply")
                st = migrate.status(conn)
            except migrate.MigrationError as e:
                raise CommandError(str(e)) from e
    finally:
        db.close()
    print(f"fleet database {redact(url)}: {st.describe()}")
    return 1 if st.newer_than_code or st.edited else 0


# -- tokens -----------------------------------------------------------------------------


def _token_dict(t: Any) -> dict[str, Any]:
    from fleet.db import iso

    return {"id": t.id, "name": t.name, "scope": t.scope, "created_by": t.created_by,
            "created_at": iso(t.created_at), "revoked_at": iso(t.revoked_at),
            "last_used_at": iso(t.last_used_at)}


def _token_create(args: argparse.Namespace) -> int:
    from fleet.tokens import TokenError, create_token

    with open_db(args) as db, db.connection() as conn:
        try:
            token, secret = create_token(conn, args.name, args.scope, args.created_by)
        except TokenError as e:
            raise CommandError(str(e)) from e
        conn.commit()
    if args.json:
        print(json.dumps({**_token_dict(token), "token": secret}))
        return 0
    print(secret)
    use = ("put it in the station's station.toml as [fleet] token (the station pushes as "
           f"{token.name!r})" if token.scope == "push"
           else "give it to the client as `Authorization: Bearer <token>`")
    print(f"fleet token {token.id} '{token.name}' (scope {token.scope}) created; the secret "
          f"above is shown only now: {use}", file=sys.stderr, flush=True)
    return 0


def _token_list(args: argparse.Namespace) -> int:
    from fleet.db import iso
    from fleet.tokens import list_tokens

    with open_db(args) as db, db.connection() as conn:
        tokens = list_tokens(conn)
    if args.json:
        print(json.dumps([_token_dict(t) for t in tokens]))
        return 0
    if not tokens:
        print("no fleet tokens; create one with `srt-station fleet token create NAME "
              "--scope push|read`")
        return 0
    print(f"{'id':>4}  {'name':<24} {'scope':<6} {'state':<8} last used")
    for t in tokens:
        print(f"{t.id:>4}  {t.name:<24} {t.scope:<6} {'active' if t.active else 'revoked':<8} "
              f"{iso(t.last_used_at) or '-'}")
    return 0


def _token_revoke(args: argparse.Namespace) -> int:
    from fleet.db import iso
    from fleet.tokens import TokenError, find_tokens, revoke_token

    with open_db(args) as db, db.connection() as conn:
        found = find_tokens(conn, args.token)
        if not found:
            raise CommandError(f"no fleet token {args.token!r}: see `srt-station fleet token "
                               "list`")
        if len(found) > 1:
            raise CommandError(f"{len(found)} tokens are named {args.token!r} (ids "
                               f"{', '.join(str(t.id) for t in found)}): give the id")
        try:
            token = revoke_token(conn, found[0].id)
        except TokenError as e:
            raise CommandError(str(e)) from e
        conn.commit()
    if args.json:
        print(json.dumps(_token_dict(token)))
    else:
        print(f"fleet token {token.id} '{token.name}' revoked at {iso(token.revoked_at)}")
    return 0


# -- re-processing ----------------------------------------------------------------------


def _since(text: str | None) -> Any:
    from datetime import UTC

    from fleet.db import check_offset
    from station.store.timestamps import parse_utc

    if text is None:
        return None
    try:
        t = parse_utc(text)
    except ValueError:
        raise CommandError(f"--since must be a date (YYYY-MM-DD) or an ISO-8601 time, got "
                           f"{text!r}") from None
    try:
        return check_offset(t, "--since") if t.tzinfo is not None else t.replace(tzinfo=UTC)
    except ValueError as e:
        raise CommandError(str(e)) from None


def _reprocess(args: argparse.Namespace) -> int:
    import time

    from fleet import jobs
    from fleet.db import iso
    from station.progress import Progress

    with open_db(args) as db:
        if args.watch is not None:
            batch_id = args.watch
            with db.connection() as conn:
                try:
                    total = jobs.progress(conn, batch_id).total
                except ValueError as e:
                    raise CommandError(str(e)) from e
        else:
            if args.model is None:
                raise CommandError("give --model M (the units' model whose runs to re-process)"
                                   " or --watch BATCH")
            if args.max_attempts < 1:
                raise CommandError("--max-attempts must be at least 1")
            since = _since(args.since)
            profile_sha = _store_profile(db, args.profile) if args.profile else None
            with db.connection() as conn:
                batch = jobs.queue_batch(conn, model=args.model, since=since,
                                         profile_sha256=profile_sha,
                                         max_attempts=args.max_attempts)
            batch_id, total = batch.id, batch.total
            what = f"{total} run(s) of model {args.model!r}" + (
                f" started since {iso(since)}" if since else "")
            note = (f"; {batch.without_recording} without a recording left out"
                    if batch.without_recording else "")
            print(f"queued batch {batch_id}: {what}{note}", file=sys.stderr, flush=True)
            if args.no_wait or total == 0:
                return _reprocess_summary(db, batch_id, args.json, waited=False)
        started = time.monotonic()
        hinted = False
        with Progress("re-processing", max(total, 1), enabled=not args.json) as bar:
            while True:
                with db.connection() as conn:
                    p = jobs.progress(conn, batch_id)
                bar.update(p.done + p.failed, f"{p.done} done, {p.failed} failed, "
                                             f"{p.running} running")
                if p.finished:
                    break
                if (not hinted and p.running == 0 and p.done + p.failed == 0
                        and time.monotonic() - started > 30):
                    print("\nno worker has taken a job yet: start `srt-station fleet worker` "
                          "(any number, on any machine with access to the database)",
                          file=sys.stderr, flush=True)
                    hinted = True
                time.sleep(0.5)
        return _reprocess_summary(db, batch_id, args.json, waited=True)


def _store_profile(db: Any, path: str) -> str:
    from psycopg.types.json import Jsonb

    from fleet.ingest import canonical_sha256
    from station.config import ConfigError, load_profile

    try:
        profile = load_profile(path)
    except (ConfigError, OSError) as e:
        raise CommandError(str(e)) from e
    body = profile.as_dict()
    sha = canonical_sha256(body)
    with db.connection() as conn:
        conn.execute("INSERT INTO profiles (sha256, name, body) VALUES (%s, %s, %s) "
                     "ON CONFLICT (sha256) DO NOTHING", (sha, profile.name, Jsonb(body)))
    return sha


def _reprocess_summary(db: Any, batch_id: int, as_json: bool, waited: bool) -> int:
    from fleet import jobs

    with db.connection() as conn:
        p = jobs.progress(conn, batch_id)
        changes = conn.execute(
            "SELECT r.passed, c.passed, count(*) FROM reprocess_jobs j "
            "JOIN coefficient_sets c ON c.job_id = j.id JOIN runs r ON r.id = j.run_id "
            "WHERE j.batch_id = %s GROUP BY 1, 2 ORDER BY 1, 2", (batch_id,)).fetchall()
        failed = jobs.failures(conn, batch_id)
    word = {True: "PASS", False: "FAIL", None: "not judged"}
    verdicts = {f"{word[a]} -> {word[b]}": int(n) for a, b, n in changes}
    summary = {"batch": batch_id, "total": p.total, "done": p.done, "failed": p.failed,
               "queued": p.queued, "running": p.running, "verdicts": verdicts,
               "failures": [{"run_id": r, "reason": why} for r, why in failed]}
    if as_json:
        print(json.dumps(summary))
    else:
        print(f"batch {batch_id}: {p.done} of {p.total} re-processed, {p.failed} failed"
              + ("" if p.finished else f", {p.queued + p.running} still to do"))
        for change, n in verdicts.items():
            print(f"  {change}: {n}")
        for f in summary["failures"]:
            print(f"  failed: run {f['run_id']}: {f['reason']}")
        if not waited and not p.finished:
            print(f"follow it with `srt-station fleet reprocess --watch {batch_id}`")
    return 0 if p.failed == 0 else 1


def _worker(args: argparse.Namespace) -> int:
    import signal

    from fleet.worker import Worker

    def done(d: Any) -> None:
        print(f"job {d.job.id}: run {d.job.run_id} (try {d.job.attempt}) {d.state}: "
              f"{d.detail} [{d.seconds:.1f} s]", flush=True)

    def terminate(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt  # SIGTERM as Ctrl-C: the job in hand goes back to the queue

    with open_db(args, max_size=3) as db:
        try:
            worker = Worker(db, args.name, lease_s=args.lease_s, poll_s=args.poll_s,
                            on_done=done)
        except ValueError as e:
            raise CommandError(str(e)) from e
        print(f"fleet worker {worker.name} waiting for jobs (Ctrl-C to stop)", file=sys.stderr,
              flush=True)
        signal.signal(signal.SIGTERM, terminate)
        finished = worker.run(exit_when_idle=args.exit_when_idle)
    print(f"fleet worker {worker.name}: {len(finished)} job(s) finished", file=sys.stderr)
    return 0
