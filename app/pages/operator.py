"""The operator's run panel at /: scan a serial, confirm, start, watch, abort, resume."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import Response

from app.middleware.auth import Operator, client_address, database
from app.middleware.errors import Conflict, StationUnavailable
from app.middleware.ids import FormId
from app.presenters.panel import panel_view
from station.config import ConfigError, Profile, profile_from_dict
from station.runner.service import StationBusy, StationService
from station.serials import serial_problem
from station.store import users as store_users
from station.store.users import User

router = APIRouter(include_in_schema=False)


def _station(request: Request) -> StationService:
    station = request.app.state.station
    if station is None:
        raise StationUnavailable(
            "This server runs without a station (no fixture or IMU): runs cannot be started "
            "here. Start it with `srt-station serve` on the station computer, or `--sim`."
        )
    return station


def current_profile(request: Request, station: StationService) -> Profile | None:
    """The newest saved version of the station's profile when an admin has saved one newer
    than the station started with (admin > Profiles); None: the station's own profile."""
    name = station.profile.name
    with database(request).read() as conn:
        row = conn.execute(
            "SELECT version, body FROM limits_versions WHERE profile_name = ?"
            " ORDER BY version DESC LIMIT 1", (name,)).fetchone()
    if row is None or int(row["version"]) <= station.profile.version:
        return None
    try:
        return profile_from_dict(json.loads(row["body"]), f"profile {name} v{row['version']}")
    except (ConfigError, ValueError) as e:
        raise Conflict(f"Saved profile {name} version {row['version']} cannot be used: {e}. "
                       "An admin must save a corrected version.") from e


def panel_serial_problem(serial: str) -> str | None:
    """None when `serial` is a well-formed serial number (station/serials.py), else what
    the operator is told."""
    if not serial:
        return "Scan or type a serial number."
    problem = serial_problem(serial)
    return None if problem is None else problem[0].upper() + problem[1:]


def render_panel(
    request: Request, status_code: int = 200, *, fresh: bool = False, **extra: object
) -> Response:
    ctx = {"panel": panel_view(request.app.state.station, fresh=fresh), "confirm_serial": "",
           "serial_value": "", "serial_error": "", "confirm_serials": [], "serial_values": []}
    ctx.update(extra)
    return request.app.state.templates.page(
        request, "operator.html", "_panel.html", ctx, status_code=status_code
    )


async def _audit(request: Request, user: User, action: str, target: str, detail: dict) -> None:
    # These routes run on the station's event loop: the write goes to the writer thread.
    ip = client_address(request)
    await database(request).run_write(lambda conn: store_users.audit(
        conn, user.name, action, target, detail, ip=ip))


# The panel routes are async: StationService is used from the event loop it runs on.
@router.get("/")
async def panel(request: Request, user: Operator, new: bool = False) -> Response:
    return render_panel(request, fresh=new)


def slot_serials_problem(serials: list[str], slots: int) -> str | None:
    """None when `serials` (one per slot, "" for an empty slot) can start a fixture run."""
    if len(serials) != slots:
        return f"Give one serial number per slot ({slots} slots, {len(serials)} given)."
    if not any(serials):
        return "Scan or type the serial number of the unit in each occupied slot."
    for i, s in enumerate(serials, start=1):
        problem = panel_serial_problem(s) if s else None
        if problem:
            return f"Slot {i}: {problem}"
    seen = [s for s in serials if s]
    dup = next((s for s in seen if seen.count(s) > 1), None)
    if dup:
        return f"“{dup}” is scanned for two slots: each unit sits in one slot."
    return None


def _slots(request: Request) -> int:
    station = request.app.state.station
    return station.slots if station is not None else 1


@router.post("/run/confirm")
async def confirm(
    request: Request, user: Operator, serial: Annotated[list[str] | None, Form()] = None
) -> Response:
    serials = [s.strip() for s in serial or [""]]
    if _slots(request) > 1:
        problem = slot_serials_problem(serials, _slots(request))
        if problem:
            return render_panel(request, 422, fresh=True, serial_values=serials,
                                serial_error=problem)
        return render_panel(request, fresh=True, confirm_serials=serials)
    problem = panel_serial_problem(serials[0])
    if problem:
        return render_panel(request, 422, fresh=True, serial_value=serials[0],
                            serial_error=problem)
    return render_panel(request, fresh=True, confirm_serial=serials[0])


@router.post("/run/start")
async def start(
    request: Request, user: Operator, serial: Annotated[list[str] | None, Form()] = None
) -> Response:
    serials = [s.strip() for s in serial or [""]]
    slots = _slots(request)
    problem = (slot_serials_problem(serials, slots) if slots > 1
               else panel_serial_problem(serials[0]))
    if problem:
        return render_panel(request, 422, fresh=True, serial_value=serials[0],
                            serial_values=serials, serial_error=problem)
    station = _station(request)
    profile = current_profile(request, station)
    try:
        run_id = await station.start_fixture_run(
            [s or None for s in serials] if slots > 1 else serials[:1], user.name, profile)
    except (StationBusy, ValueError, RuntimeError) as e:  # a run is active, not started, ...
        raise Conflict(f"The run could not start: {e}") from e
    used = profile or station.profile
    detail: dict = {"serial": serials[0], "profile": used.name, "version": used.version}
    if slots > 1:
        detail["serials"] = serials
    await _audit(request, user, "run.start", f"run:{run_id}", detail)
    return render_panel(request)


@router.post("/run/abort")
async def abort(
    request: Request,
    user: Operator,
    run_id: FormId,
    reason: Annotated[str, Form()] = "operator abort",
) -> Response:
    reason = reason.strip() or "operator abort"
    station = _station(request)
    try:
        await station.abort(run_id, user.name, reason)
    except (ValueError, RuntimeError) as e:
        raise Conflict(f"Run {run_id} could not be aborted: {e}") from e
    await _audit(request, user, "run.abort", f"run:{run_id}", {"reason": reason})
    return render_panel(request)


@router.post("/run/resume")
async def resume(request: Request, user: Operator, run_id: FormId) -> Response:
    station = _station(request)
    try:
        await station.resume(run_id, user.name)
    except (StationBusy, ValueError, RuntimeError) as e:
        raise Conflict(f"Run {run_id} could not be resumed: {e}") from e
    await _audit(request, user, "run.resume", f"run:{run_id}", {})
    return render_panel(request)
