"""The filter of a run listing and its order: one RunFilter, one Direction.

The MES API's listing on a station (station.mes.records) and on the fleet (fleet.storage,
PostgreSQL) and the station's history interface (station.history) filter runs with this
one `RunFilter`, whose times are aware datetimes: each database compares them in its own
form of started_at (the station's text, PostgreSQL's timestamptz).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Literal

Direction = Literal["desc", "asc"]


@dataclass(frozen=True)
class RunFilter:
    """Filters of a run listing; times aware datetimes."""

    since: datetime | None = None  # started_at >= since
    until: datetime | None = None  # started_at < until
    outcome: str | None = None
    serial: str | None = None
    station: str | None = None  # the station's name (a fleet holds several)
