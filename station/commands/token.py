"""`srt-station token create|list|revoke`: API tokens for the MES (read access to /api/v1)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from station.cli import CommandError
from station.store import SchemaError, open_database
from station.store.tokens import ApiToken, TokenError, create_token, find_tokens, list_tokens
from station.store.tokens import revoke_token as store_revoke

DEFAULT_DB = "var/station.db"


def register(p: argparse.ArgumentParser) -> None:
    cmds = p.add_subparsers(dest="token_command", metavar="ACTION", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--db", default=DEFAULT_DB, help=f"station database (default {DEFAULT_DB})")
        q.add_argument("--json", action="store_true", help="print JSON instead of text")

    c = cmds.add_parser("create", help="create a token and print it once")
    c.add_argument("name", help="who uses the token, e.g. mes-line-3")
    c.add_argument("--created-by", default=None, help="who asked for it (for the record)")
    common(c)
    c.set_defaults(func=_create)

    ls = cmds.add_parser("list", help="list tokens (never their secrets)")
    common(ls)
    ls.set_defaults(func=_list)

    r = cmds.add_parser("revoke", help="revoke a token at once")
    r.add_argument("token", metavar="ID|NAME", help="token id (see `token list`) or unique name")
    common(r)
    r.set_defaults(func=_revoke)


def _open(path: str):
    if path != ":memory:" and not Path(path).parent.is_dir():
        raise CommandError(f"database directory {Path(path).parent} does not exist")
    try:
        return open_database(path)
    except SchemaError as e:
        raise CommandError(str(e)) from e


def _as_dict(t: ApiToken) -> dict:
    return {
        "id": t.id,
        "name": t.name,
        "scope": t.scope,
        "created_by": t.created_by,
        "created_at": t.created_at,
        "revoked_at": t.revoked_at,
        "last_used_at": t.last_used_at,
        "use_count": t.use_count,
    }


def _create(args: argparse.Namespace) -> int:
    with _open(args.db) as db:
        try:
            token, secret = create_token(db, args.name, created_by=args.created_by)
        except TokenError as e:
            raise CommandError(str(e)) from e
    if args.json:
        print(json.dumps({**_as_dict(token), "token": secret}))
    else:
        print(secret)
        print(
            f"token {token.id} '{token.name}' (scope {token.scope}) created; the secret above "
            "is shown only now: give it to the MES as `Authorization: Bearer <token>`",
            flush=True,
        )
    return 0


def _list(args: argparse.Namespace) -> int:
    with _open(args.db) as db:
        tokens = list_tokens(db)
    if args.json:
        print(json.dumps([_as_dict(t) for t in tokens]))
        return 0
    if not tokens:
        print("no API tokens; create one with `srt-station token create NAME`")
        return 0
    print(f"{'id':>4}  {'name':<24} {'scope':<6} {'state':<8} {'uses':>7}  last used")
    for t in tokens:
        state = "active" if t.active else "revoked"
        print(
            f"{t.id:>4}  {t.name:<24} {t.scope:<6} {state:<8} {t.use_count:>7}  "
            f"{t.last_used_at or '-'}"
        )
    return 0


def _revoke(args: argparse.Namespace) -> int:
    with _open(args.db) as db:
        found = find_tokens(db, args.token)
        if not found:
            raise CommandError(f"no API token {args.token!r}: see `srt-station token list`")
        if len(found) > 1:
            ids = ", ".join(str(t.id) for t in found)
            raise CommandError(
                f"{len(found)} tokens are named {args.token!r} (ids {ids}): give the id"
            )
        try:
            token = store_revoke(db, found[0].id)
        except TokenError as e:
            raise CommandError(str(e)) from e
    if args.json:
        print(json.dumps(_as_dict(token)))
    else:
        print(f"token {token.id} '{token.name}' revoked at {token.revoked_at}")
    return 0
