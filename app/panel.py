"""What the operator panel shows, built from the station service's snapshot.

The panel template reads only `PanelView`, so the page does not depend on the runner's
internal shapes; `panel_view` is the one place that knows them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

TILE_STATES = ("pending", "moving", "settling", "averaging", "rotating", "done", "repeated",
               "failed")


@dataclass(frozen=True)
class Tile:
    key: str
    label: str
    state: str
    attempt: int = 1


@dataclass(frozen=True)
class PanelView:
    available: bool
    active: bool = False
    run_id: int | None = None
    serial: str | None = None
    tiles: list[Tile] = field(default_factory=list)
    step: str = ""
    time_left_s: float | None = None
    inner_deg: float | None = None
    outer_deg: float | None = None
    imu_rate_hz: float | None = None
    imu_healthy: bool = True
    imu_health: str = ""
    outcome: str | None = None
    reasons: list[str] = field(default_factory=list)
    instructions: list[str] = field(default_factory=list)
    interrupted: list[dict[str, Any]] = field(default_factory=list)


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def panel_view(station: Any) -> PanelView:
    if station is None:
        return PanelView(available=False, instructions=[
            "This server runs without a station: runs cannot be started here."])
    snap = station.snapshot()
    tiles = [
        Tile(key=str(_get(t, "key")), label=str(_get(t, "label", _get(t, "seq_id", ""))),
             state=str(_get(t, "state", "pending")), attempt=int(_get(t, "attempt", 1) or 1))
        for t in _get(snap, "tiles", []) or []
    ]
    interrupted = [
        {"run_id": _get(r, "run_id", _get(r, "id")), "serial": _get(r, "serial"),
         "started_at": _get(r, "started_at")}
        for r in (station.interrupted_runs() or [])
    ]
    return PanelView(
        available=True,
        active=bool(_get(snap, "active", False)),
        run_id=_get(snap, "run_id"),
        serial=_get(snap, "serial"),
        tiles=tiles,
        step=str(_get(snap, "step", "") or ""),
        time_left_s=_get(snap, "time_left_s"),
        inner_deg=_get(snap, "inner_deg"),
        outer_deg=_get(snap, "outer_deg"),
        imu_rate_hz=_get(snap, "imu_rate_hz"),
        imu_healthy=bool(_get(snap, "imu_healthy", True)),
        imu_health=str(_get(snap, "imu_health", "") or ""),
        outcome=_get(snap, "outcome"),
        reasons=list(_get(snap, "reasons", []) or []),
        instructions=list(_get(snap, "instructions", []) or []),
        interrupted=interrupted,
    )
