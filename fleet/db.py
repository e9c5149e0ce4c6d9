"""The fleet database: a psycopg connection pool on PostgreSQL, schema checked at open.

    db = open_fleet("postgresql://fleet@db-host/fleet")   # applies pending migrations
    with db.connection() as conn:                          # a pooled connection
        with conn.transaction():
            conn.execute(...)
    db.close()

Connections are UTC (`timestamptz` values come back as aware UTC datetimes), name
themselves `srt-fleet` in pg_stat_activity, and are in autocommit mode: what must be
atomic runs in `with conn.transaction():`. Every function of this package takes a
connection, so one transaction can span several of them.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from typing import Any

import psycopg
from psycopg.types.datetime import DateLoader, TimestamptzLoader
from psycopg_pool import ConnectionPool, PoolTimeout

from fleet import migrate
from station.store.timestamps import parse_utc, utc_text

__all__ = ["FleetDatabase", "FleetDbError", "check_offset", "iso", "open_fleet", "parse_iso",
           "parse_run_time", "redact"]

log = logging.getLogger(__name__)


class FleetDbError(Exception):
    """The fleet database cannot be reached or used; the message says what to do."""


def redact(url: str) -> str:
    """The URL without its password, for messages."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", url)


def check_url(url: str) -> str:
    if not url.startswith(("postgresql://", "postgres://")):
        raise FleetDbError(
            f"fleet database {url!r} is not a PostgreSQL URL: give "
            "postgresql://USER@HOST[:PORT]/DBNAME"
        )
    return url


def iso(t: datetime | None) -> str | None:
    """A timestamp in the station's text form: ISO-8601 UTC, milliseconds, `Z`."""
    if t is None:
        return None
    return utc_text(t)


#: The UTC offsets real time zones have (-12:00 to +14:00): a time with another is refused
#: wherever the fleet takes one (PostgreSQL refuses some, Python cannot convert others).
UTC_OFFSETS = (timedelta(hours=-12), timedelta(hours=14))
#: The years a run's time may fall in: a record's times outside them are refused on
#: ingest (formats.md section 11).
RUN_YEARS = (2000, 2099)


def check_offset(t: datetime, what: str) -> datetime:
    """`t` (aware) if its UTC offset is one of `UTC_OFFSETS`; ValueError naming `what`."""
    offset = t.utcoffset()
    if offset is not None and not UTC_OFFSETS[0] <= offset <= UTC_OFFSETS[1]:
        minutes = round(offset.total_seconds() / 60)
        sign = "-" if minutes < 0 else "+"
        raise ValueError(f"{what} has the UTC offset {sign}{abs(minutes) // 60:02d}:"
                         f"{abs(minutes) % 60:02d}, which no time zone has (real offsets are "
                         f"-12:00 to +14:00), got {t.isoformat()!r}")
    return t


def parse_iso(text: str, what: str) -> datetime:
    """The station's timestamp text as an aware datetime with a real offset; ValueError
    naming `what`."""
    try:
        t = parse_utc(text)
    except (TypeError, ValueError, AttributeError):
        raise ValueError(f"{what} must be an ISO-8601 time, got {text!r}") from None
    if t.tzinfo is None:
        raise ValueError(f"{what} must carry a time zone (Z), got {text!r}")
    return check_offset(t, what)


def parse_run_time(text: str, what: str) -> datetime:
    """A run's time as a record states it (`parse_iso`) in the years `RUN_YEARS`;
    ValueError naming `what` and the rule otherwise."""
    t = parse_iso(text, what)
    # The local year first: converting a time near year 1 or 9999 to UTC can overflow.
    if not RUN_YEARS[0] <= t.year <= RUN_YEARS[1] or not (
            RUN_YEARS[0] <= t.astimezone(UTC).year <= RUN_YEARS[1]):
        raise ValueError(f"{what} must be a time in the years {RUN_YEARS[0]} to "
                         f"{RUN_YEARS[1]}, got {text!r}")
    return t


class _ReadableTimestamptz(TimestamptzLoader):
    """timestamptz as Python reads it, or None (with a log line) for a stored value that no
    datetime can hold (after year 9999, 'infinity'): one damaged row never fails a read."""

    def load(self, data: Any) -> datetime | None:  # type: ignore[override]
        try:
            return super().load(data)
        except psycopg.DataError as e:
            log.warning("fleet database: a stored time %r cannot be read (%s); shown as "
                        "missing", bytes(data).decode(errors="replace"), e)
            return None


class _ReadableDate(DateLoader):
    """date as Python reads it, or None with a log line (as `_ReadableTimestamptz`)."""

    def load(self, data: Any) -> Any:
        try:
            return super().load(data)
        except psycopg.DataError as e:
            log.warning("fleet database: a stored date %r cannot be read (%s); skipped",
                        bytes(data).decode(errors="replace"), e)
            return None


def _configure(conn: psycopg.Connection) -> None:
    conn.execute("SET TIME ZONE 'UTC'")
    conn.execute("SET application_name = 'srt-fleet'")
    conn.adapters.register_loader("timestamptz", _ReadableTimestamptz)
    conn.adapters.register_loader("date", _ReadableDate)


class FleetDatabase:
    """A pool of connections to one fleet database. Thread-safe."""

    def __init__(self, url: str, *, min_size: int = 1, max_size: int = 10,
                 timeout_s: float = 10.0) -> None:
        self.url = check_url(url)
        # One direct connection first: a wrong URL, a missing database or a server that is
        # down fails at once with PostgreSQL's own reason (the pool would only time out).
        try:
            psycopg.connect(url, connect_timeout=max(1, int(timeout_s))).close()
        except psycopg.Error as e:
            reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise FleetDbError(
                f"cannot connect to the fleet database {redact(url)}: {reason}") from e
        # Autocommit: a single statement needs no BEGIN/COMMIT round trips; work that
        # must be atomic says so with `conn.transaction()`. No check on checkout (it costs
        # a round trip per request): a connection broken by a server restart fails its
        # request once (503, which a station retries) and the pool replaces it.
        self.pool = ConnectionPool(
            url, min_size=min_size, max_size=max_size, open=False, configure=_configure,
            timeout=timeout_s, name="srt-fleet", kwargs={"autocommit": True},
        )
        try:
            self.pool.open(wait=True, timeout=timeout_s)
        except PoolTimeout as e:
            self.pool.close()
            raise FleetDbError(
                f"cannot connect to the fleet database {redact(url)} within {timeout_s:g} s"
            ) from e

    @contextmanager
    def connection(self) -> Iterator[psycopg.Connection]:
        try:
            with self.pool.connection() as conn:
                yield conn
        except PoolTimeout as e:
            raise FleetDbError(
                f"no fleet database connection free within {self.pool.timeout:g} s "
                f"({self.pool.max_size} in use): the database is overloaded or unreachable"
            ) from e

    def close(self) -> None:
        self.pool.close()

    def __enter__(self) -> FleetDatabase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_fleet(url: str, *, max_size: int = 10, upgrade: bool = True) -> FleetDatabase:
    """Connect and bring the schema up to date (`upgrade=False`: only check it)."""
    db = FleetDatabase(url, max_size=max_size)
    try:
        with db.connection() as conn:
            try:
                if upgrade:
                    migrate.apply(conn)
                st = migrate.status(conn)
                if st.newer_than_code or st.edited or st.pending:
                    raise FleetDbError(f"fleet database {redact(url)}: {st.describe()}"
                                       + ("; run `srt-station fleet db upgrade`"
                                          if st.pending and not st.newer_than_code else ""))
            except migrate.MigrationError as e:
                raise FleetDbError(f"fleet database {redact(url)}: {e}") from e
    except BaseException:
        db.close()
        raise
    return db
