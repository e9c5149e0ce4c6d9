"""SQLite storage: the connection (`db.Database`), the migrations runner, and queries.

Timestamps are ISO-8601 UTC text with millisecond precision and a `Z` suffix
(`2026-12-13T19:03:15.123Z`, `timestamps.utcnow()`), so that they sort as text. Durations
and times on the IMU sample clock are floats in seconds (`duration_s`, `start_t0`, ...).
JSON columns hold UTF-8 JSON text and are checked with `json_valid`.
"""

from station.store.db import Database, SchemaError, open_database
from station.store.timestamps import utcnow

__all__ = ["Database", "SchemaError", "open_database", "utcnow"]
