"""What the operator panel shows, built from the station service's snapshot.

The panel template reads only `PanelView`, so the page does not depend on the runner's
internal shapes; `panel_view` is the one place that knows them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from station.states import Outcome, TileState

if TYPE_CHECKING:
    from station.runner.service import StationService


@dataclass(frozen=True)
class Tile:
    key: str
    label: str
    state: TileState
    attempt: int = 1


@dataclass(frozen=True)
class UnitPanel:
    """One slot's unit in a fixture run of several: its tiles and its own result."""

    slot: int
    serial: str
    run_id: int | None
    tiles: list[Tile]
    outcome: Outcome | None = None
    reasons: list[str] = field(default_factory=list)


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
    outcome: Outcome | None = None
    reasons: list[str] = field(default_factory=list)
    #: The run failed only on checks an engineer may approve: these (the panel says so).
    needs_approval: list[str] = field(default_factory=list)
    instructions: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    interrupted: list[dict[str, Any]] = field(default_factory=list)
    #: The fixture's slots; with more than one the panel scans a serial per slot and
    #: shows a row of tiles and a result per unit (`units`).
    slots: int = 1
    units: list[UnitPanel] = field(default_factory=list)
    #: The database's disk: free space and days left at the current rate.
    disk: str = ""


def imu_health(imu: dict[str, Any]) -> tuple[bool, str]:
    """(healthy, words) from the snapshot's IMU figures."""
    if not imu.get("connected"):
        why = imu.get("last_error") or "no data"
        return False, f"IMU not connected: {why}"
    missing = int(imu.get("missing") or 0)
    crc = int(imu.get("crc_errors") or 0)
    words = f"{missing} missing, {crc} CRC errors"
    if imu.get("last_error"):
        return False, f"{words}; {imu['last_error']}"
    return True, words


def panel_view(station: StationService | None, *, fresh: bool = False) -> PanelView:
    """The panel of `station` now. `fresh`: the operator asked for the next unit, so the
    last run's result is not shown (a run in progress always is)."""
    if station is None:
        return PanelView(available=False, instructions=[
            "This server runs without a station: runs cannot be started here."])
    snap = station.snapshot()
    busy = bool(snap["busy"])
    tiles = _tiles(snap.get("tiles"))
    interrupted = [
        {"run_id": r["id"], "serial": r.get("serial"), "started_at": r.get("started_at")}
        for r in station.interrupted_runs()
    ] if snap.get("interrupted_runs") else []
    healthy, health = imu_health(snap.get("imu") or {})
    fixture = snap.get("fixture") or {}
    outcome = snap.get("outcome")
    show_result = not busy and outcome is not None and not fresh
    slots = int(snap.get("slots") or 1)
    units = [UnitPanel(slot=int(u["slot"]), serial=str(u["serial"]), run_id=u.get("run_id"),
                       tiles=_tiles(u.get("tiles")),
                       outcome=Outcome(u["outcome"]) if u.get("outcome") else None,
                       reasons=list(u.get("reasons") or []))
             for u in snap.get("units") or []] if slots > 1 and (busy or show_result) else []
    return PanelView(
        available=True,
        active=busy,
        run_id=snap.get("run_id") if busy or show_result else None,
        serial=snap.get("serial") if busy or show_result else None,
        tiles=tiles if busy or show_result else [],
        step=str(snap.get("step") or ""),
        time_left_s=snap.get("time_left_s") if busy else None,
        inner_deg=fixture.get("inner"),
        outer_deg=fixture.get("outer"),
        imu_rate_hz=(snap.get("imu") or {}).get("rate_hz"),
        imu_healthy=healthy,
        imu_health=health,
        outcome=Outcome(outcome) if show_result else None,
        reasons=list(snap.get("reasons") or []) if show_result else [],
        needs_approval=list(snap.get("needs_approval") or []) if show_result else [],
        instructions=list(snap.get("instructions") or []),
        warnings=list(snap.get("warnings") or []) if busy else [],
        interrupted=interrupted,
        slots=slots,
        units=units,
        disk=str((snap.get("disk") or {}).get("description") or ""),
    )


def _tiles(tiles: list[dict[str, Any]] | None) -> list[Tile]:
    return [
        Tile(key=str(t["key"]), label=str(t.get("id") or t["key"]), state=TileState(t["state"]),
             attempt=int(t.get("attempt") or 1))
        # In the order the fixture runs them (the schedule may reorder the profile's list).
        for t in sorted(tiles or [], key=lambda t: t.get("position", 0))
    ]
