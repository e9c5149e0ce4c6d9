"""Forward-only migrations of the fleet's PostgreSQL schema (migrations/fleet/NNNN_*.sql).

The same rules as the station's SQLite migrations (station.store.migrate, whose file
discovery and status this reuses): files applied in numeric order, each in one transaction
together with its row in `schema_migrations` (version, name, sha256, applied_at); a
database holding a version no file has (written by newer software) or an applied file whose
checksum changed (edited after release) is refused. A transaction-scoped advisory lock
serialises two processes migrating at once (two fleet servers starting together): the
second finds the work done.
"""

from __future__ import annotations

import re
from pathlib import Path

import psycopg

from station.store.migrate import Migration, MigrationError, Status, discover, migrations_dir

__all__ = ["MigrationError", "Status", "apply", "fleet_migrations_dir", "status"]

# Any constant: the key of the advisory lock that serialises migrators of one database.
_LOCK_KEY = 0x5254_464C  # "RTFL"

_BOOKKEEPING = """
CREATE TABLE IF NOT EXISTS schema_migrations (
    version     integer PRIMARY KEY,
    name        text NOT NULL,
    sha256      text NOT NULL,
    applied_at  timestamptz NOT NULL DEFAULT now()
)
"""

_TX_CONTROL = re.compile(r"^\s*(BEGIN|COMMIT|ROLLBACK|START\s+TRANSACTION|END)\b\s*;",
                         re.IGNORECASE | re.MULTILINE)
_DOLLAR_QUOTED = re.compile(r"\$([A-Za-z_]*)\$.*?\$\1\$", re.DOTALL)


def fleet_migrations_dir() -> Path:
    return migrations_dir() / "fleet"


def _files(directory: Path | None) -> list[Migration]:
    return discover(directory or fleet_migrations_dir())


def _applied(conn: psycopg.Connection) -> dict[int, str]:
    exists = conn.execute("SELECT to_regclass('schema_migrations')").fetchone()
    if exists is None or exists[0] is None:
        return {}
    return {int(v): str(s) for v, s in conn.execute(
        "SELECT version, sha256 FROM schema_migrations")}


def status(conn: psycopg.Connection, directory: Path | None = None) -> Status:
    files = _files(directory)
    known = {m.version: m for m in files}
    latest = files[-1].version if files else 0
    applied = _applied(conn)
    current = max(applied, default=0)
    newer = current > latest or any(v not in known for v in applied)
    edited = [v for v, sha in sorted(applied.items()) if v in known and known[v].sha256 != sha]
    pending = [m.version for m in files if m.version not in applied]
    return Status(current, latest, sorted(applied), pending, newer, edited)


def _check_file(m: Migration) -> None:
    # A function body ($$ ... $$) may hold BEGIN/END of its own: look outside those.
    m_tx = _TX_CONTROL.search(_DOLLAR_QUOTED.sub("", m.sql))
    if m_tx:
        raise MigrationError(f"{m.path.name}: contains {m_tx.group(1).upper()}; each file "
                             "already runs in one transaction")


def apply(conn: psycopg.Connection, directory: Path | None = None) -> list[int]:
    """Apply every pending migration on `conn` (outside any transaction); versions applied."""
    files = _files(directory)
    for m in files:
        _check_file(m)
    done: list[int] = []
    for m in files:
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_LOCK_KEY,))
            st = status(conn, directory)
            if st.newer_than_code or st.edited:
                raise MigrationError(st.describe())
            if m.version in st.applied:
                continue
            conn.execute(_BOOKKEEPING)
            try:
                # No parameters: sent as one simple-protocol script, so a file may hold
                # many statements; the transaction around it makes it all or nothing.
                conn.execute(m.sql.encode("utf-8"))
            except psycopg.Error as e:
                raise MigrationError(f"{m.path.name}: {str(e).strip()}") from e
            conn.execute("INSERT INTO schema_migrations (version, name, sha256) "
                         "VALUES (%s, %s, %s)", (m.version, m.name, m.sha256))
        done.append(m.version)
    st = status(conn, directory)
    if st.newer_than_code or st.edited:
        raise MigrationError(st.describe())
    return done
