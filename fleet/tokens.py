"""Fleet tokens: `push` for a station (its NAME is the station), `read` for API clients.

Secrets look like the station's API tokens (`srt_` + 32 random bytes) and are stored only
as their sha256 (station.store.tokens.hash_token: 256 bits of entropy need no slow KDF).
A push token's NAME is the station name the fleet records on every run pushed with it, so
a station cannot store runs under another station's name. Revocation takes effect on the
next request. `last_used_at` is written at most once a minute per token, so a busy
station's pushes do not all queue on one row lock.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Literal

import psycopg
from psycopg.rows import class_row

from station.store.tokens import TOKEN_PREFIX, hash_token

Scope = Literal["push", "read"]
SCOPES: tuple[Scope, ...] = ("push", "read")

_TOUCH_EVERY = timedelta(minutes=1)
_COLUMNS = "id, name, scope, created_by, created_at, revoked_at, last_used_at"


class TokenError(ValueError):
    """A token operation that cannot be done; the message says why."""


@dataclass(frozen=True)
class FleetToken:
    id: int
    name: str
    scope: Scope
    created_by: str | None
    created_at: datetime
    revoked_at: datetime | None
    last_used_at: datetime | None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


def create_token(conn: psycopg.Connection, name: str, scope: str,
                 created_by: str | None = None) -> tuple[FleetToken, str]:
    """A new token: (its record, the secret). The secret is not stored; commit after."""
    name = name.strip()
    if not name:
        raise TokenError("a token needs a NAME: the station's name for `push`, the "
                         "client's (e.g. mes-line-3) for `read`")
    if scope not in SCOPES:
        raise TokenError(f"unknown scope {scope!r}: use push (a station) or read (API clients)")
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    with conn.cursor(row_factory=class_row(FleetToken)) as cur:
        token = cur.execute(
            f"INSERT INTO tokens (name, scope, token_hash, created_by) VALUES (%s, %s, %s, %s) "
            f"RETURNING {_COLUMNS}", (name, scope, hash_token(secret), created_by)).fetchone()
    assert token is not None
    return token, secret


def list_tokens(conn: psycopg.Connection) -> list[FleetToken]:
    """Every token, newest first, revoked ones included (they stay for the record)."""
    with conn.cursor(row_factory=class_row(FleetToken)) as cur:
        return cur.execute(f"SELECT {_COLUMNS} FROM tokens ORDER BY id DESC").fetchall()


def find_tokens(conn: psycopg.Connection, ref: str) -> list[FleetToken]:
    """Tokens matching `ref`: an id (digits) or a name."""
    with conn.cursor(row_factory=class_row(FleetToken)) as cur:
        if ref.isdigit():
            return cur.execute(f"SELECT {_COLUMNS} FROM tokens WHERE id = %s",
                               (int(ref),)).fetchall()
        return cur.execute(f"SELECT {_COLUMNS} FROM tokens WHERE name = %s ORDER BY id",
                           (ref,)).fetchall()


def revoke_token(conn: psycopg.Connection, token_id: int) -> FleetToken:
    """Revoke now (idempotent: an already revoked token keeps its time)."""
    with conn.cursor(row_factory=class_row(FleetToken)) as cur:
        token = cur.execute(
            f"UPDATE tokens SET revoked_at = coalesce(revoked_at, now()) WHERE id = %s "
            f"RETURNING {_COLUMNS}", (token_id,)).fetchone()
    if token is None:
        raise TokenError(f"no fleet token with id {token_id}: see `srt-station fleet token list`")
    return token


def authenticate(conn: psycopg.Connection, secret: str) -> FleetToken | None:
    """The active token whose secret this is (None: unknown or revoked). One read; the
    use is recorded (a second statement) at most once a minute."""
    if not secret.startswith(TOKEN_PREFIX):
        return None
    with conn.cursor(row_factory=class_row(FleetToken)) as cur:
        token = cur.execute(
            f"SELECT {_COLUMNS} FROM tokens WHERE token_hash = %s AND revoked_at IS NULL",
            (hash_token(secret),)).fetchone()
    if token is not None and (token.last_used_at is None or
                              datetime.now(UTC) - token.last_used_at > _TOUCH_EVERY):
        conn.execute("UPDATE tokens SET last_used_at = now() WHERE id = %s AND "
                     "(last_used_at IS NULL OR last_used_at < now() - %s)",
                     (token.id, _TOUCH_EVERY))
    if not conn.autocommit:
        conn.commit()
    return token
