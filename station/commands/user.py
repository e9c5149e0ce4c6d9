"""`srt-station user add|list|passwd|disable|enable`: station accounts from the shell.

The password is read from stdin (one line), never from the command line, where it would
show in the process list and the shell history.
"""

from __future__ import annotations

import argparse
import getpass
import sqlite3
import sys

from station.cli import CommandError
from station.store import Database, SchemaError, open_database
from station.store import users as store_users

DEFAULT_DB = "var/station.db"


def register(p: argparse.ArgumentParser) -> None:
    cmds = p.add_subparsers(dest="user_command", metavar="ACTION", required=True)

    def db_arg(q: argparse.ArgumentParser) -> None:
        q.add_argument("--db", default=DEFAULT_DB, help=f"station database (default {DEFAULT_DB})")

    a = cmds.add_parser("add", help="add a user; the password is read from stdin")
    a.add_argument("name")
    a.add_argument("--role", required=True, choices=store_users.ROLES)
    db_arg(a)
    a.set_defaults(func=_add)

    ls = cmds.add_parser("list", help="list users")
    db_arg(ls)
    ls.set_defaults(func=_list)

    pw = cmds.add_parser("passwd", help="set a user's password, read from stdin")
    pw.add_argument("name")
    db_arg(pw)
    pw.set_defaults(func=_passwd)

    for action in ("disable", "enable"):
        q = cmds.add_parser(action, help=f"{action} a user's login")
        q.add_argument("name")
        db_arg(q)
        q.set_defaults(func=_set_disabled, disabled=action == "disable")


def read_password(prompt: str = "Password: ") -> str:
    """One line from stdin; asks without echo when stdin is a terminal."""
    if sys.stdin.isatty():
        first = getpass.getpass(prompt)
        if getpass.getpass("Again: ") != first:
            raise CommandError("the two passwords differ; nothing changed")
        return first
    line = sys.stdin.readline()
    if not line:
        raise CommandError(
            'no password on stdin: pipe it in, e.g. `echo "$PW" | srt-station user add ...`'
        )
    return line.rstrip("\r\n")


def _open(path: str) -> Database:
    try:
        return open_database(path)
    except SchemaError as e:
        raise CommandError(str(e)) from e


def _audit_actor() -> str:
    return f"shell:{getpass.getuser()}"


def _add(args: argparse.Namespace) -> int:
    password = read_password()
    with _open(args.db) as db, db.write() as conn:
        try:
            user = store_users.create_user(conn, args.name, args.role, password)
        except store_users.UserError as e:
            raise CommandError(str(e)) from e
        store_users.audit(conn, _audit_actor(), "user.create", f"user:{user.name}",
                          {"role": user.role})
    print(f"added {user.role} {user.name}")
    return 0


def _list(args: argparse.Namespace) -> int:
    with _open(args.db) as db, db.read() as conn:
        for u in store_users.list_users(conn):
            state = "disabled" if u.disabled else "enabled"
            print(f"{u.name:<24} {u.role:<9} {state:<8} last login {u.last_login_at or '-'}")
    return 0


def _find(conn: sqlite3.Connection, name: str) -> store_users.User:
    user = store_users.get_user_by_name(conn, name)
    if user is None:
        raise CommandError(f"no user named {name!r}; see `srt-station user list`")
    return user


def _passwd(args: argparse.Namespace) -> int:
    password = read_password("New password: ")
    with _open(args.db) as db, db.write() as conn:
        user = _find(conn, args.name)
        try:
            store_users.set_password(conn, user.id, password)
        except store_users.UserError as e:
            raise CommandError(str(e)) from e
        store_users.audit(conn, _audit_actor(), "user.password", f"user:{user.name}")
    print(f"password of {user.name} changed; their sessions are logged out")
    return 0


def _set_disabled(args: argparse.Namespace) -> int:
    with _open(args.db) as db, db.write() as conn:
        user = _find(conn, args.name)
        store_users.set_disabled(conn, user.id, args.disabled)
        action = "user.disable" if args.disabled else "user.enable"
        store_users.audit(conn, _audit_actor(), action, f"user:{user.name}")
    print(f"{user.name} {'disabled' if args.disabled else 'enabled'}")
    return 0
