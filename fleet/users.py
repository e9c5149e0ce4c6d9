"""Engineers' logins on the fleet (migrations/fleet/0002): the station's rules on PostgreSQL.

    create_user(conn, "erin", "engineer", password)   # `srt-station fleet user create`
    FleetAccounts(db)                                  # app/middleware/accounts.py's interface

Users, roles, argon2id hashes, the password rules and the constant-time refusal of an
unknown name are the station's (station.store.users: `User`, `Session`,
`password_matches`); sessions store only the SHA-256 of their cookie token. The pages'
session, CSRF and rate-limit code (app/middleware/auth.py, app/pages/login.py) is the station's own.
"""

from __future__ import annotations

import secrets
from datetime import UTC, datetime, timedelta

import psycopg

from fleet.db import FleetDatabase, iso
from station.store.tokens import hash_token
from station.store.users import (
    Session,
    User,
    UserError,
    check_password_rules,
    check_role,
    checked_user_name,
    hash_password,
    password_matches,
)

__all__ = ["FleetAccounts", "UserError", "create_user", "list_users"]

_COLS = "u.id, u.username, u.role, u.disabled, u.created_at, u.last_login_at"


def _user(row: tuple) -> User:
    return User(id=int(row[0]), name=row[1], role=row[2], disabled=bool(row[3]),
                created_at=iso(row[4]) or "", last_login_at=iso(row[5]))


def create_user(conn: psycopg.Connection, name: str, role: str, password: str) -> User:
    """A new fleet user (the station's rules for names, roles and passwords)."""
    name = checked_user_name(name)
    check_role(role)
    check_password_rules(password)
    row = conn.execute(
        "INSERT INTO users (username, role, password_hash) VALUES (%s, %s, %s) "
        "ON CONFLICT (username) DO NOTHING RETURNING id, username, role, disabled, "
        "created_at, last_login_at", (name, role, hash_password(password))).fetchone()
    if row is None:
        raise UserError(f"a fleet user named {name!r} already exists")
    return _user(row)


def list_users(conn: psycopg.Connection) -> list[User]:
    return [_user(r) for r in conn.execute(f"SELECT {_COLS} FROM users u ORDER BY username")]


class FleetAccounts:
    """app/middleware/accounts.py's `Accounts` on the fleet database."""

    def __init__(self, db: FleetDatabase) -> None:
        self.db = db

    def session_for(self, token: str) -> Session | None:
        with self.db.connection() as conn:
            row = conn.execute(
                f"SELECT {_COLS}, s.csrf_token, s.expires_at FROM sessions s "
                "JOIN users u ON u.id = s.user_id WHERE s.token_hash = %s "
                "AND s.expires_at > now() AND NOT u.disabled", (hash_token(token),)).fetchone()
        if row is None:
            return None
        return Session(user=_user(row[:6]), csrf_token=row[6], expires_at=iso(row[7]) or "")

    def authenticate(self, name: str, password: str) -> User | None:
        with self.db.connection() as conn:
            row = conn.execute(f"SELECT {_COLS}, u.password_hash FROM users u "
                               "WHERE u.username = %s", (name,)).fetchone()
        if not password_matches(None if row is None else row[6], password):
            return None
        assert row is not None
        return None if row[3] else _user(row[:6])

    def login_failed(self, name: str | None, ip: str) -> None:
        with self.db.connection() as conn:
            conn.execute("INSERT INTO audit_log (username, action, ip) VALUES (%s, %s, %s)",
                         (name, "login.failed", ip))

    def start_session(self, user: User, ttl_s: float, ip: str) -> str:
        token = secrets.token_urlsafe(32)
        expires = datetime.now(UTC) + timedelta(seconds=ttl_s)
        with self.db.connection() as conn, conn.transaction():
            conn.execute("INSERT INTO sessions (token_hash, user_id, csrf_token, expires_at) "
                         "VALUES (%s, %s, %s, %s)",
                         (hash_token(token), user.id, secrets.token_urlsafe(32), expires))
            conn.execute("UPDATE users SET last_login_at = now() WHERE id = %s", (user.id,))
            conn.execute("INSERT INTO audit_log (username, action, target, ip) "
                         "VALUES (%s, 'login', %s, %s)", (user.name, f"user:{user.name}", ip))
            conn.execute("DELETE FROM sessions WHERE expires_at <= now()")
        return token

    def end_session(self, token: str, user: User, ip: str) -> None:
        with self.db.connection() as conn, conn.transaction():
            conn.execute("DELETE FROM sessions WHERE token_hash = %s", (hash_token(token),))
            conn.execute("INSERT INTO audit_log (username, action, target, ip) "
                         "VALUES (%s, 'logout', %s, %s)", (user.name, f"user:{user.name}", ip))
