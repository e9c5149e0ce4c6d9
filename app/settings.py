"""Settings of the web app: everything `create_app` needs to know, in one frozen value."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: A serial number as barcode labels carry it: capitals, digits and dashes, 3 to 32 long.
DEFAULT_SERIAL_PATTERN = r"[A-Z0-9][A-Z0-9-]{2,31}"


@dataclass(frozen=True)
class AppSettings:
    """What the web app is built from; `create_app(settings)` reads nothing else.

    `db_path` is the station's SQLite file. Sessions expire `session_ttl_s` after the
    login. `login_max_failures` failed logins for one user name within `login_window_s`
    block that name until the window has passed; `login_max_failures_per_address` do the
    same for a client address. The address limit is higher because the people at one
    station share its address (loopback), and one fumbling operator must not lock out
    the shift.
    """

    db_path: Path
    station_name: str = "SRT station"
    session_ttl_s: float = 8 * 3600.0
    cookie_secure: bool = False  # loopback http by default; set True behind TLS
    login_max_failures: int = 5
    login_max_failures_per_address: int = 20
    login_window_s: float = 300.0
    serial_pattern: str = DEFAULT_SERIAL_PATTERN
    templates_dir: Path = field(default=ROOT / "templates")
    static_dir: Path = field(default=ROOT / "static")

    def __post_init__(self) -> None:
        try:
            re.compile(self.serial_pattern)
        except re.error as e:
            raise ValueError(f"serial_pattern {self.serial_pattern!r} is not a regex: {e}") from e
        if self.session_ttl_s <= 0:
            raise ValueError(f"session_ttl_s must be positive, got {self.session_ttl_s}")
