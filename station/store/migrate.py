"""Forward-only schema migrations: numbered SQL files applied in order, each atomically.

Files are `migrations/NNNN_name.sql` at the repository root (next to `station/`), applied
in numeric order; gaps are allowed (0001, 0002, 0004). Each file runs in one
`BEGIN IMMEDIATE` transaction together with its bookkeeping: a row in
`schema_migrations` (version, name, sha256 of the file, applied_at) and
`PRAGMA user_version = NNNN`. A file must not contain BEGIN/COMMIT of its own.

A database whose version is above the newest file is refused (written by newer
software); so is one where an applied file's checksum differs (a migration edited after
release: add a new numbered file instead).
"""

from __future__ import annotations

import hashlib
import os
import re
import sqlite3
from dataclasses import dataclass
from pathlib import Path

from station.store.timestamps import utcnow

_FILE_RE = re.compile(r"^(\d{4})_([A-Za-z0-9_]+)\.sql$")

# An override for unusual layouts (a non-editable install, a packaged copy).
ENV_DIR = "SRT_STATION_MIGRATIONS"


class MigrationError(Exception):
    """A migration could not be applied or the database does not match the code."""


@dataclass(frozen=True)
class Migration:
    version: int
    name: str
    path: Path
    sql: str

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.sql.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Status:
    current: int
    latest: int
    applied: list[int]
    pending: list[int]
    newer_than_code: bool
    edited: list[int]

    def describe(self) -> str:
        if self.newer_than_code:
            return (
                f"schema version {self.current} is newer than this software knows "
                f"(up to {self.latest}): use a newer srt-station, do not downgrade"
            )
        if self.edited:
            return (
                f"migration(s) {', '.join(f'{v:04d}' for v in self.edited)} changed after they "
                "were applied: restore the released file and add a new numbered migration"
            )
        if self.pending:
            return f"schema version {self.current}, pending: {self.pending}"
        return f"schema version {self.current}, up to date"


def migrations_dir() -> Path:
    """The migrations/ folder: $SRT_STATION_MIGRATIONS, else the repository's."""
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env)
    # station/store/migrate.py -> repository root; works from the source tree and from an
    # editable install (which imports straight from the source tree).
    return Path(__file__).resolve().parents[2] / "migrations"


def discover(directory: Path | None = None) -> list[Migration]:
    directory = directory or migrations_dir()
    if not directory.is_dir():
        raise MigrationError(
            f"migrations folder {directory} not found: run from the source tree, install "
            f"with `pip install -e .`, or set {ENV_DIR}"
        )
    found: dict[int, Migration] = {}
    for p in sorted(directory.iterdir()):
        if p.suffix != ".sql":
            continue
        m = _FILE_RE.match(p.name)
        if not m:
            raise MigrationError(f"migration file {p.name}: name must be NNNN_name.sql")
        version = int(m.group(1))
        if version == 0:
            raise MigrationError(f"migration file {p.name}: numbers start at 0001")
        if version in found:
            raise MigrationError(
                f"migration number {version:04d} used twice: {found[version].path.name} "
                f"and {p.name}"
            )
        found[version] = Migration(version, m.group(2), p, p.read_text(encoding="utf-8"))
    return [found[v] for v in sorted(found)]


def split_statements(sql: str) -> list[str]:
    """Split a script into complete statements (triggers with BEGIN...END stay whole)."""
    statements: list[str] = []
    buf = ""
    for line in sql.splitlines(keepends=True):
        buf += line
        if sqlite3.complete_statement(buf):
            if buf.strip().strip(";").strip():
                statements.append(buf.strip())
            buf = ""
    rest = "\n".join(
        ln for ln in buf.splitlines() if ln.strip() and not ln.strip().startswith("--")
    )
    if rest.strip():
        raise MigrationError(f"incomplete SQL statement at end of file: {rest.strip()[:60]!r}")
    return statements


_BOOKKEEPING = """
CREATE TABLE IF NOT EXISTS schema_migrations (
    version    INTEGER PRIMARY KEY,
    name       TEXT NOT NULL,
    sha256     TEXT NOT NULL,
    applied_at TEXT NOT NULL
)
"""


def _applied(conn: sqlite3.Connection) -> dict[int, str]:
    exists = conn.execute(
        "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_migrations'"
    ).fetchone()
    if not exists:
        return {}
    return {int(r[0]): str(r[1]) for r in conn.execute(
        "SELECT version, sha256 FROM schema_migrations"
    )}


def status(conn: sqlite3.Connection, directory: Path | None = None) -> Status:
    files = discover(directory)
    known = {m.version: m for m in files}
    latest = files[-1].version if files else 0
    current = int(conn.execute("PRAGMA user_version").fetchone()[0])
    applied = _applied(conn)
    newer = current > latest or any(v not in known for v in applied)
    edited = [v for v, sha in sorted(applied.items()) if v in known and known[v].sha256 != sha]
    pending = [m.version for m in files if m.version not in applied]
    return Status(current, latest, sorted(applied), pending, newer, edited)


def apply(conn: sqlite3.Connection, directory: Path | None = None) -> list[int]:
    """Apply every pending migration on `conn` (autocommit connection); versions applied."""
    files = discover(directory)
    done: list[int] = []
    for m in files:
        conn.execute("BEGIN IMMEDIATE")
        try:
            # Checked inside the write transaction: another process may have just applied it.
            st = status(conn, directory)
            if st.newer_than_code or st.edited:
                raise MigrationError(st.describe())
            if m.version in st.applied:
                conn.execute("ROLLBACK")
                continue
            conn.execute(_BOOKKEEPING)
            for stmt in split_statements(m.sql):
                head = stmt.lstrip().split(None, 1)[0].upper() if stmt.strip() else ""
                if head in ("BEGIN", "COMMIT", "END", "ROLLBACK"):
                    raise MigrationError(
                        f"{m.path.name}: contains {head}; each file already runs in one "
                        "transaction"
                    )
                try:
                    conn.execute(stmt)
                except sqlite3.Error as e:
                    raise MigrationError(f"{m.path.name}: {e} in: {stmt[:80]!r}") from e
            conn.execute(
                "INSERT INTO schema_migrations (version, name, sha256, applied_at) "
                "VALUES (?, ?, ?, ?)",
                (m.version, m.name, m.sha256, utcnow()),
            )
            conn.execute(f"PRAGMA user_version = {max(st.current, m.version)}")
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        done.append(m.version)
    if not files:
        return done
    # Nothing pending but the database may still be newer or edited: say so.
    st = status(conn, directory)
    if st.newer_than_code or st.edited:
        raise MigrationError(st.describe())
    return done
