"""`srt-station fleet ...`: the fleet server on PostgreSQL and its tools.

    fleet serve     --database URL [--host --port]     the server stations push to
    fleet db        status|upgrade --database URL      the fleet schema (migrations/fleet)
    fleet token     create NAME --scope push|read | list | revoke ID|NAME
    fleet reprocess --model M [--since DATE] [--profile FILE] [--no-wait]
    fleet worker    [--once] [--name NAME]              process re-processing jobs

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
                   help="most database connections at once (default 10)")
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
        serve_fleet(db, args.host, args.port, on_ready=ready)
    except OSError as e:
        raise CommandError(f"cannot serve on {args.host}:{args.port}: {e}") from e
    finally:
        db.close()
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
