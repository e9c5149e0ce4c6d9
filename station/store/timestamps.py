"""The station's one timestamp form: ISO-8601 UTC text with milliseconds and a `Z` suffix.

    utcnow()              # '2026-12-13T19:03:15.123Z'
    utc_text(t)           # an aware datetime in that form
    parse_utc(text)       # that form (or any ISO-8601 text) back to a datetime

The form of SQLite's `strftime('%Y-%m-%dT%H:%M:%fZ', 'now')`, which the schema uses for
column defaults, so values written by Python and by SQL sort together as text
(docs/architecture.md, "Conventions"). The store, the API, the MES record, the outbox and
the fleet all write their timestamps with `utc_text`; nothing else formats one.
"""

from __future__ import annotations

from datetime import UTC, datetime


def utc_text(t: datetime) -> str:
    """`t` (aware) as ISO-8601 UTC text with milliseconds and `Z`."""
    return t.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def utcnow() -> str:
    """Now as ISO-8601 UTC text with milliseconds, e.g. `2026-12-13T19:03:15.123Z`."""
    return utc_text(datetime.now(UTC))


def parse_utc(text: str) -> datetime:
    """ISO-8601 text (`Z` or an offset; naive when it has neither) as a datetime;
    ValueError when it is not ISO-8601."""
    return datetime.fromisoformat(text.replace("Z", "+00:00"))
