"""Users, login sessions and the audit log: the queries behind login and administration.

Passwords are stored as argon2id hashes (argon2-cffi defaults). A session is a random token
held by the browser in a cookie; only its SHA-256 is stored, so a copy of the database does
not let anyone log in. Every function takes a connection: a `db.write()` connection for
changes, any connection for reads.
"""

from __future__ import annotations

import hashlib
import json
import secrets
import sqlite3
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError

from station.store.timestamps import utc_text, utcnow

#: Roles in increasing power; a role may do everything the roles before it may.
ROLES: tuple[str, ...] = ("operator", "engineer", "admin")
MIN_PASSWORD_LENGTH = 8

_hasher = PasswordHasher()


class UserError(ValueError):
    """A user change that cannot be made (unknown role, name taken, short password, ...)."""


@dataclass(frozen=True)
class User:
    id: int
    name: str
    role: str
    disabled: bool
    created_at: str
    last_login_at: str | None

    @property
    def rank(self) -> int:
        """1 operator, 2 engineer, 3 admin."""
        return ROLES.index(self.role) + 1

    def may(self, role: str) -> bool:
        """Whether this user holds `role` or a more powerful one."""
        return self.rank >= ROLES.index(role) + 1


@dataclass(frozen=True)
class Session:
    user: User
    csrf_token: str
    expires_at: str


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def check_password_rules(password: str) -> None:
    if len(password) < MIN_PASSWORD_LENGTH:
        raise UserError(f"password is too short: use at least {MIN_PASSWORD_LENGTH} characters")


def checked_user_name(name: str) -> str:
    """The user name as stored (trimmed), or UserError when it breaks the rules."""
    name = name.strip()
    if not name or len(name) > 64 or any(c.isspace() for c in name):
        raise UserError("user name must be 1 to 64 characters without spaces")
    return name


def check_role(role: str) -> None:
    if role not in ROLES:
        raise UserError(f"unknown role {role!r}; choose one of {', '.join(ROLES)}")


def _user(row: sqlite3.Row) -> User:
    return User(
        id=int(row["id"]),
        name=str(row["username"]),
        role=str(row["role"]),
        disabled=bool(row["disabled"]),
        created_at=str(row["created_at"]),
        last_login_at=row["last_login_at"],
    )


_USER_COLS = "id, username, role, disabled, created_at, last_login_at"


def create_user(conn: sqlite3.Connection, name: str, role: str, password: str) -> User:
    name = checked_user_name(name)
    check_role(role)
    check_password_rules(password)
    if conn.execute("SELECT 1 FROM users WHERE username = ?", (name,)).fetchone():
        raise UserError(f"a user named {name!r} already exists")
    cur = conn.execute(
        "INSERT INTO users (username, role, password_hash) VALUES (?, ?, ?)",
        (name, role, hash_password(password)),
    )
    row = conn.execute(f"SELECT {_USER_COLS} FROM users WHERE id = ?", (cur.lastrowid,)).fetchone()
    return _user(row)


def get_user(conn: sqlite3.Connection, user_id: int) -> User | None:
    row = conn.execute(f"SELECT {_USER_COLS} FROM users WHERE id = ?", (user_id,)).fetchone()
    return _user(row) if row else None


def get_user_by_name(conn: sqlite3.Connection, name: str) -> User | None:
    row = conn.execute(f"SELECT {_USER_COLS} FROM users WHERE username = ?", (name,)).fetchone()
    return _user(row) if row else None


def list_users(conn: sqlite3.Connection) -> list[User]:
    return [_user(r) for r in conn.execute(f"SELECT {_USER_COLS} FROM users ORDER BY username")]


def count_admins(conn: sqlite3.Connection) -> int:
    row = conn.execute("SELECT count(*) FROM users WHERE role = 'admin' AND disabled = 0")
    return int(row.fetchone()[0])


def authenticate(conn: sqlite3.Connection, name: str, password: str) -> User | None:
    """The enabled user with this name and password, or None.

    Unknown names cost one argon2 computation too (hashing the password with the same
    parameters costs what verifying it does), so that timing does not tell which names exist.
    """
    row = conn.execute(
        f"SELECT {_USER_COLS}, password_hash FROM users WHERE username = ?", (name,)
    ).fetchone()
    if not password_matches(None if row is None else row["password_hash"], password):
        return None
    if row["disabled"]:
        return None
    return _user(row)


def password_matches(stored_hash: str | None, password: str) -> bool:
    """Whether `password` is the one of `stored_hash` (None: no such user, which costs one
    argon2 computation too, so that timing does not tell which names exist)."""
    if stored_hash is None:
        _hasher.hash(password)
        return False
    try:
        _hasher.verify(stored_hash, password)
    except (VerificationError, InvalidHashError):
        return False
    return True


def record_login(conn: sqlite3.Connection, user_id: int) -> None:
    conn.execute("UPDATE users SET last_login_at = ? WHERE id = ?", (utcnow(), user_id))


def set_password(conn: sqlite3.Connection, user_id: int, password: str) -> None:
    check_password_rules(password)
    conn.execute(
        "UPDATE users SET password_hash = ? WHERE id = ?", (hash_password(password), user_id)
    )
    # A new password ends every session of the old one.
    conn.execute("DELETE FROM sessions WHERE user_id = ?", (user_id,))


def set_role(conn: sqlite3.Connection, user_id: int, role: str) -> None:
    check_role(role)
    conn.execute("UPDATE users SET role = ? WHERE id = ?", (role, user_id))


def set_disabled(conn: sqlite3.Connection, user_id: int, disabled: bool) -> None:
    conn.execute("UPDATE users SET disabled = ? WHERE id = ?", (int(disabled), user_id))
    if disabled:
        conn.execute("DELETE FROM sessions WHERE user_id = ?", (user_id,))


# -- sessions -------------------------------------------------------------------------


def _token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create_session(conn: sqlite3.Connection, user_id: int, ttl_s: float) -> tuple[str, Session]:
    """A new session for `user_id`; returns the cookie token (shown once) and the session."""
    token = secrets.token_urlsafe(32)
    csrf = secrets.token_urlsafe(32)
    expires = utc_text(datetime.now(UTC) + timedelta(seconds=ttl_s))
    conn.execute(
        "INSERT INTO sessions (token_hash, user_id, csrf_token, expires_at) VALUES (?, ?, ?, ?)",
        (_token_hash(token), user_id, csrf, expires),
    )
    user = get_user(conn, user_id)
    assert user is not None
    return token, Session(user=user, csrf_token=csrf, expires_at=expires)


def session_for(conn: sqlite3.Connection, token: str) -> Session | None:
    """The live session of this cookie token: not expired, user enabled; else None."""
    row = conn.execute(
        f"SELECT s.csrf_token, s.expires_at, {', '.join('u.' + c for c in _USER_COLS.split(', '))}"
        " FROM sessions s JOIN users u ON u.id = s.user_id"
        " WHERE s.token_hash = ? AND s.expires_at > ? AND u.disabled = 0",
        (_token_hash(token), utcnow()),
    ).fetchone()
    if row is None:
        return None
    return Session(user=_user(row), csrf_token=row["csrf_token"], expires_at=row["expires_at"])


def delete_session(conn: sqlite3.Connection, token: str) -> None:
    conn.execute("DELETE FROM sessions WHERE token_hash = ?", (_token_hash(token),))


def purge_expired_sessions(conn: sqlite3.Connection) -> int:
    return conn.execute("DELETE FROM sessions WHERE expires_at <= ?", (utcnow(),)).rowcount


# -- audit log ------------------------------------------------------------------------


@dataclass(frozen=True)
class AuditEntry:
    id: int
    ts: str
    username: str | None
    action: str
    target: str
    detail: dict[str, Any]
    ip: str | None


def audit(
    conn: sqlite3.Connection,
    username: str | None,
    action: str,
    target: str = "",
    detail: dict[str, Any] | None = None,
    ip: str | None = None,
) -> None:
    """Record that `username` did `action` ("run.start") to `target` ("run:12").

    `username` None means the station itself or a machine client.
    """
    conn.execute(
        "INSERT INTO audit_log (username, action, target, detail, ip) VALUES (?, ?, ?, ?, ?)",
        (username, action, target, json.dumps(detail or {}, sort_keys=True), ip),
    )


def list_audit(
    conn: sqlite3.Connection,
    *,
    limit: int = 200,
    before_id: int | None = None,
    username: str | None = None,
    action_prefix: str | None = None,
) -> list[AuditEntry]:
    """Newest first; `before_id` pages further back."""
    where, params = [], []
    if before_id is not None:
        where.append("id < ?")
        params.append(before_id)
    if username:
        where.append("username = ?")
        params.append(username)
    if action_prefix:
        where.append("action LIKE ? ESCAPE '\\'")
        params.append(action_prefix.replace("\\", "\\\\").replace("%", "\\%") + "%")
    sql = "SELECT id, ts, username, action, target, detail, ip FROM audit_log"
    if where:
        sql += " WHERE " + " AND ".join(where)
    sql += " ORDER BY id DESC LIMIT ?"
    params.append(limit)
    return [
        AuditEntry(
            id=int(r["id"]), ts=str(r["ts"]), username=r["username"], action=str(r["action"]),
            target=str(r["target"] or ""), detail=json.loads(r["detail"] or "{}"), ip=r["ip"],
        )
        for r in conn.execute(sql, params)
    ]
