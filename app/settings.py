"""Settings of the web app: everything `create_app` needs to know, in one frozen value."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from app.middleware.peer import parse_networks
from station.config import DEFAULT_REQUEST_TIMEOUT_S

if TYPE_CHECKING:
    from station.config import StationConfig

ROOT = Path(__file__).resolve().parent.parent

#: Form bodies: every form of the station is a few fields.
DEFAULT_BODY_LIMIT = 64 * 1024
#: Larger limits where a form needs them: a product profile pasted as JSON text.
BODY_LIMITS = {"/admin/profiles": 256 * 1024}

@dataclass(frozen=True)
class AppSettings:
    """What the web app is built from; `create_app(settings)` reads nothing else.

    `db_path` is the station's SQLite file (None on the fleet server, whose database is
    PostgreSQL: fleet.server.create_fleet_app). Sessions expire `session_ttl_s` after the
    login. `login_max_failures` failed logins for one user name within `login_window_s`
    block that name until the window has passed; `login_max_failures_per_address` do the
    same for a client address. The address limit is higher because the people at one
    station share its address (loopback), and one fumbling operator must not lock out
    the shift.
    """

    db_path: Path | None
    station_name: str = "SRT station"
    session_ttl_s: float = 8 * 3600.0
    cookie_secure: bool = False  # loopback http by default; set True behind TLS
    behind_tls: bool = False
    trusted_proxies: tuple[str, ...] = ()
    password_check_slots: int | None = None
    body_limit: int = DEFAULT_BODY_LIMIT
    body_limits: Mapping[str, int] = field(default_factory=lambda: dict(BODY_LIMITS))
    login_max_failures: int = 5
    login_max_failures_per_address: int = 20
    login_window_s: float = 300.0
    request_timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S
    templates_dir: Path = field(default=ROOT / "templates")
    static_dir: Path = field(default=ROOT / "static")

    def __post_init__(self) -> None:
        object.__setattr__(self, "trusted_proxies", tuple(self.trusted_proxies))
        parse_networks(self.trusted_proxies)  # a bad entry fails here, named
        if self.session_ttl_s <= 0:
            raise ValueError(f"session_ttl_s must be positive, got {self.session_ttl_s}")
        if not self.request_timeout_s > 0:
            raise ValueError(f"request_timeout_s must be positive, got {self.request_timeout_s}")


def station_settings(db_path: Path, station_name: str, config: StationConfig | None) -> AppSettings:
    """The settings `srt-station serve` runs with: the [web] keys of the station config."""
    if config is None:
        return AppSettings(db_path=db_path, station_name=station_name)
    return AppSettings(
        db_path=db_path, station_name=station_name, cookie_secure=config.web_secure_cookies,
        behind_tls=config.web_behind_tls, trusted_proxies=config.web_trusted_proxies,
        request_timeout_s=config.web_request_timeout_s,
    )
