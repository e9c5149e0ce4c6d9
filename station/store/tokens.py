"""API tokens for machine clients (the MES): created once, stored only as a hash.

A token is `srt_` + 32 random bytes (base64url). Only its sha256 is stored: a token carries
256 bits of entropy, so a fast hash is enough (a password KDF protects low-entropy secrets,
which these are not) and a lookup by hash is one index probe. Every successful use bumps
`use_count` and `last_used_at` in the same statement that checks `revoked_at`, so a
revocation takes effect on the very next request.
"""

from __future__ import annotations

import hashlib
import secrets
import sqlite3
from dataclasses import dataclass

from station.store.db import Database
from station.store.timestamps import utcnow

TOKEN_PREFIX = "srt_"
#: The only scope there is: read access to /api/v1.
SCOPE_READ = "read"


@dataclass(frozen=True)
class ApiToken:
    id: int
    name: str
    scope: str
    created_by: str | None
    created_at: str
    revoked_at: str | None
    last_used_at: str | None
    use_count: int

    @property
    def active(self) -> bool:
        return self.revoked_at is None

    @classmethod
    def from_row(cls, row: sqlite3.Row) -> ApiToken:
        return cls(
            id=int(row["id"]),
            name=str(row["name"]),
            scope=str(row["scope"]),
            created_by=row["created_by"],
            created_at=str(row["created_at"]),
            revoked_at=row["revoked_at"],
            last_used_at=row["last_used_at"],
            use_count=int(row["use_count"]),
        )


class TokenError(ValueError):
    """A token operation that cannot be done (unknown token, empty name)."""


_COLUMNS = "id, name, scope, created_by, created_at, revoked_at, last_used_at, use_count"


def hash_token(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def create_token(
    db: Database, name: str, *, scope: str = SCOPE_READ, created_by: str | None = None
) -> tuple[ApiToken, str]:
    """A new token named `name`: (its record, the secret). The secret is not stored."""
    name = name.strip()
    if not name:
        raise TokenError("a token needs a name that says who uses it, e.g. 'mes-line-3'")
    if scope != SCOPE_READ:
        raise TokenError(f"unknown scope {scope!r}: the API has only {SCOPE_READ!r}")
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    with db.write() as conn:
        row = conn.execute(
            "INSERT INTO api_tokens (name, token_hash, scope, created_by, created_at) "
            f"VALUES (?, ?, ?, ?, ?) RETURNING {_COLUMNS}",
            (name, hash_token(secret), scope, created_by, utcnow()),
        ).fetchone()
    return ApiToken.from_row(row), secret


def list_tokens(db: Database) -> list[ApiToken]:
    """Every token, newest first, revoked ones included (they stay for the record)."""
    rows = db.query(f"SELECT {_COLUMNS} FROM api_tokens ORDER BY id DESC")
    return [ApiToken.from_row(r) for r in rows]


def get_token(db: Database, token_id: int) -> ApiToken | None:
    row = db.query_one(f"SELECT {_COLUMNS} FROM api_tokens WHERE id = ?", (token_id,))
    return ApiToken.from_row(row) if row else None


def find_tokens(db: Database, ref: str) -> list[ApiToken]:
    """Tokens matching `ref`: an id (digits) or a name."""
    if ref.isdigit():
        found = get_token(db, int(ref))
        return [found] if found else []
    rows = db.query(f"SELECT {_COLUMNS} FROM api_tokens WHERE name = ? ORDER BY id", (ref,))
    return [ApiToken.from_row(r) for r in rows]


def revoke_token(db: Database, token_id: int) -> ApiToken:
    """Revoke token `token_id` now (idempotent: an already revoked token stays as it was)."""
    with db.write() as conn:
        row = conn.execute(
            "UPDATE api_tokens SET revoked_at = coalesce(revoked_at, ?) WHERE id = ? "
            f"RETURNING {_COLUMNS}",
            (utcnow(), token_id),
        ).fetchone()
    if row is None:
        raise TokenError(f"no API token with id {token_id}: see `srt-station token list`")
    return ApiToken.from_row(row)


def authenticate(db: Database, secret: str, *, scope: str = SCOPE_READ) -> ApiToken | None:
    """The active token whose secret is `secret` and that has `scope`, counting this use.

    None for an unknown, revoked or out-of-scope token (the caller answers 401).
    """
    if not secret.startswith(TOKEN_PREFIX):
        return None
    with db.write() as conn:
        row = conn.execute(
            "UPDATE api_tokens SET use_count = use_count + 1, last_used_at = ? "
            "WHERE token_hash = ? AND revoked_at IS NULL AND scope = ? "
            f"RETURNING {_COLUMNS}",
            (utcnow(), hash_token(secret), scope),
        ).fetchone()
    return ApiToken.from_row(row) if row else None
