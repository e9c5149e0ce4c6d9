"""Opaque pagination cursors for GET /api/v1/runs: a keyset position, base64url-encoded.

A cursor is the (started_at, id) of the last run of a page and the direction of the
listing. The next page is "strictly after that key", so runs inserted while a client pages
are neither skipped nor repeated: new runs sort before the first page of a newest-first
listing and after the current position of an ascending one.
"""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass
from datetime import datetime
from typing import Literal

from app.middleware.ids import INT64_MAX

Direction = Literal["desc", "asc"]


class CursorError(ValueError):
    """The cursor string was not produced by this API (or was altered)."""


@dataclass(frozen=True)
class Cursor:
    started_at: str
    run_id: int
    direction: Direction

    def encode(self) -> str:
        raw = json.dumps([1, self.direction, self.started_at, self.run_id], separators=(",", ":"))
        return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")

    @classmethod
    def decode(cls, text: str) -> Cursor:
        try:
            raw = base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))
            version, direction, started_at, run_id = json.loads(raw)
        except (binascii.Error, ValueError, TypeError, UnicodeDecodeError) as e:
            raise CursorError(f"cursor {text!r} is not a cursor returned by this API") from e
        if (
            version != 1
            or direction not in ("desc", "asc")
            or not isinstance(started_at, str)
            or not isinstance(run_id, int)
            or isinstance(run_id, bool)
            # SQLite's integers: a larger one would make the page's query overflow.
            or not 1 <= run_id <= INT64_MAX
            or not _is_time(started_at)
        ):
            raise CursorError(f"cursor {text!r} is not a cursor returned by this API")
        return cls(started_at=started_at, run_id=run_id, direction=direction)


def _is_time(text: str) -> bool:
    """Whether `text` is an ISO-8601 time with a zone, as the stored start times are."""
    try:
        t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return False
    return t.tzinfo is not None
