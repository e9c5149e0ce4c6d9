"""Engineer pages of one run: detail, sequence plots, downloads, approval, re-processing."""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import Response

from app.middleware.auth import Engineer, client_address, database
from app.middleware.downloads import attachment
from app.middleware.errors import BadRequest, Conflict, NotFound
from app.middleware.ids import PathId, QueryIds
from app.presenters.coefficients import check_rows, coefficient_rows
from app.presenters.noise_charts import allan_charts
from app.presenters.quality import SequenceQuality, sequence_quality
from app.presenters.recordings import decimated_rates, digest_header
from app.presenters.reprocess_form import check_reprocess_options
from app.presenters.run_summary import run_summary
from station.config import ConfigError, profile_from_dict
from station.recording import RecordingError
from station.runner.approval import ApprovalError, approve_run
from station.runner.reprocess import NothingToReprocess, ReprocessError, reprocess_run
from station.states import Phase, SequenceStatus
from station.store import queries
from station.store import raw as store_raw
from station.store import runs as store_runs
from station.store import users as store_users
from station.store.data_quality import run_data_quality
from station.store.prune import pruned_in
from station.store.recordings import recording_file
from station.store.stored_run import StoredRunDataError, StoredRunError
from station.verdict import VerdictTable

router = APIRouter(include_in_schema=False)

GYRO_COLORS = ("#d62728", "#2ca02c", "#1f77b4")


def _load_run(request: Request, run_id: int) -> dict[str, Any]:
    with database(request).read() as conn:
        run = queries.run(conn, run_id)
        if run is None:
            raise NotFound(f"There is no run {run_id}.")
        run["sequences"] = queries.sequence_results(conn, run_id)
        run["events"] = queries.events(conn, run_id)
        run["coefficient_sets"] = queries.coefficient_sets(conn, run_id)
        run["raw_chunks"] = queries.raw_chunk_count(conn, run_id)
        run["raw_data_pruned"] = pruned_in(conn, run_id)
        run["data_quality"] = run_data_quality(conn, run_id)
    return run


def residual_chart(result: dict[str, Any] | None) -> dict[str, Any] | None:
    """Residuals of each sequence's measurement vector after the solution, in micro-g."""
    seqs = (result or {}).get("sequences") or []
    rows = [s for s in seqs if s.get("residual_mps2") is not None]
    if not rows:
        return None
    width = max(len(s["residual_mps2"]) for s in rows)
    names = ["dA_H 1", "dA_H 2", "down start", "down end"][:width]
    if width > 4:
        names += [f"r{i}" for i in range(4, width)]
    g = 9.80665e-6
    data: list[list[float | None]] = [list(range(len(rows)))]
    for i in range(width):
        data.append([
            (s["residual_mps2"][i] / g) if i < len(s["residual_mps2"]) else None for s in rows
        ])
    colors = ("#d62728", "#2ca02c", "#1f77b4", "#9467bd") + ("#777",) * max(0, width - 4)
    return {
        "title": "Residuals per sequence (ug): " + " ".join(
            f"{i}={s.get('key')}/{s.get('id', '')}" for i, s in enumerate(rows)),
        "x_label": "sequence #", "y_label": "ug",
        "series": [{"label": n, "color": c, "points": True}
                   for n, c in zip(names, colors, strict=False)],
        "data": data,
    }


def _solved(run: dict[str, Any]) -> tuple[dict[str, Any] | None, VerdictTable | None]:
    """The run's (latest) solved coefficient set and its stored verdict table."""
    solved = [c for c in run["coefficient_sets"] if c["kind"] == "solved"]
    if not solved:
        return None, None
    return solved[-1], store_runs.verdict_table(solved[-1])


def _profile_note(run: dict[str, Any]) -> tuple[str, int | None]:
    """A note when the run's stored profile cannot be read, and its iterations."""
    if not run["profile"]:
        return "The run recorded no profile, so no limits are shown.", None
    try:
        profile = profile_from_dict(run["profile"], "the run's profile")
    except ConfigError as e:
        return f"The run's profile cannot be read by this software ({e}).", None
    return "", profile.iterations


@router.get("/runs/{run_id}")
def run_detail(request: Request, user: Engineer, run_id: PathId) -> Response:
    run = _load_run(request, run_id)
    cs, table = _solved(run)
    note, iterations = _profile_note(run)
    if table is not None and not table.judged:
        note = "This coefficient set is not judged: it was recorded before verdicts were stored."
    return request.app.state.templates.render(request, "run.html", {
        "run": run, "rows": coefficient_rows(table) if table else [],
        "checks": check_rows(table) if table else [], "coefficient_set": cs,
        "limits_note": note, "result": run["result"] or {},
        "residuals": residual_chart(run["result"]), "allan": allan_charts(run["result"]),
        "quality": sequence_qualities(run),
        "summary": run_summary(run, table, run["data_quality"]),
        "profile_iterations": iterations,
        "siblings": store_runs.fixture_run_siblings(database(request), run_id),
    })


def sequence_qualities(run: dict[str, Any]) -> dict[int, SequenceQuality]:
    """The readable quality of each attempt (by sequence_results id); the attempt the
    solution used (the last complete one of each calibration sequence) with its fit
    residual."""
    used: dict[str, int] = {}
    for s in run["sequences"]:
        if s["phase"] == Phase.CALIBRATION and s["status"] == SequenceStatus.OK:
            used[s["seq_key"]] = s["id"]
    residuals = {r.get("key"): r for r in (run["result"] or {}).get("sequences") or []}
    stillness = (run["profile"] or {}).get("stillness") or {}
    return {s["id"]: sequence_quality(
        s, residual=residuals.get(s["seq_key"]) if used.get(s["seq_key"]) == s["id"] else None,
        stillness=stillness) for s in run["sequences"]}


@router.get("/runs/{run_id}/sequences/{seq_key}/{attempt}/plot")
def sequence_plot(
    request: Request, user: Engineer, run_id: PathId, seq_key: str, attempt: PathId,
    phase: str = "calibration",
) -> Response:
    if phase not in tuple(Phase):
        raise BadRequest(f"phase must be {' or '.join(Phase)}")
    data = store_raw.read_sequence(database(request), run_id, phase, seq_key, attempt)
    if data.n == 0:
        raise NotFound(f"Run {run_id} has no raw data for {seq_key} attempt {attempt}.")
    d = decimated_rates(data.t, data.dtheta, data.dv)
    axes = ("x", "y", "z")
    gyro = {
        "title": f"{seq_key} attempt {attempt}: angular rate (deg/s)", "x_label": "t (s)",
        "y_label": "deg/s",
        "series": [{"label": f"ω{a}", "color": c} for a, c in zip(axes, GYRO_COLORS, strict=True)],
        "data": [d["t"], *d["gyro"]],
    }
    accel = {
        "title": f"{seq_key} attempt {attempt}: specific force (m/s²)", "x_label": "t (s)",
        "y_label": "m/s²",
        "series": [{"label": f"f{a}", "color": c} for a, c in zip(axes, GYRO_COLORS, strict=True)],
        "data": [d["t"], *d["accel"]],
    }
    return request.app.state.templates.render(request, "_sequence_plot.html", {
        "id": f"{phase}-{seq_key}-{attempt}", "gyro": gyro, "accel": accel,
        "n": data.n, "missing": data.missing, "crc_errors": data.crc_errors,
    })


@router.get("/runs/{run_id}/recording.npz")
def download_recording(request: Request, user: Engineer, run_id: PathId) -> Response:
    try:
        rec = recording_file(database(request), run_id)
    except StoredRunDataError as e:
        raise Conflict(f"Run {run_id}'s stored raw data cannot be read: {e}") from e
    except StoredRunError as e:
        raise NotFound(f"No recording: {e}.") from e
    except RecordingError as e:
        raise Conflict(f"Run {run_id}'s data do not form a valid recording: {e}") from e
    name = f"{rec.serial}-run{run_id}.npz"
    return Response(rec.body, media_type="application/octet-stream",
                    headers={**attachment(name), **digest_header(rec.body)})


@router.get("/runs/{run_id}/coefficients.json")
def download_coefficients(request: Request, user: Engineer, run_id: PathId) -> Response:
    run = _load_run(request, run_id)
    cs, table = _solved(run)
    if cs is None or table is None:
        raise NotFound(f"Run {run_id} has no solved coefficient set.")
    body = {
        "serial": run["serial"], "run_id": run_id, "outcome": run["outcome"],
        "coefficient_set_id": cs["id"], "created_at": cs["created_at"],
        "approved_by": cs["approved_by"], "approved_at": cs["approved_at"],
        "passed": None if cs["passed"] is None else bool(cs["passed"]),
        "coefficients": cs["values"], "errors": cs["errors"], "sigma": cs["sigma"],
        "verdicts": table.as_dict(),
    }
    name = f"{run['serial']}-run{run_id}-coefficients.json"
    return Response(json.dumps(body, indent=2), media_type="application/json",
                    headers=attachment(name))


@router.post("/runs/{run_id}/coefficients/{set_id}/approve")
def approve(request: Request, user: Engineer, run_id: PathId, set_id: PathId) -> Response:
    db = database(request)
    with db.write() as conn:
        try:
            approve_run(conn, run_id, set_id, user.name)
        except LookupError as e:
            raise NotFound(str(e)) from e
        except ApprovalError as e:
            raise Conflict(str(e)) from e
        store_users.audit(conn, user.name, "coefficients.approve", f"coefficient_set:{set_id}",
                          {"run_id": run_id}, ip=client_address(request))
    return run_detail(request, user, run_id)


@router.post("/runs/{run_id}/reprocess")
async def reprocess(
    request: Request,
    user: Engineer,
    run_id: PathId,
    iterations: Annotated[int | None, Form(ge=1, le=20)] = None,
    tolerance: Annotated[float | None, Form(gt=0)] = None,
) -> Response:
    """Process the stored raw data again with the run's own profile (iterations and
    tolerance overridable on the form; blank keeps the profile's); shown beside the
    original, never stored over it."""
    check_reprocess_options(iterations, tolerance)
    db = database(request)
    run = _load_run(request, run_id)
    try:
        new = await asyncio.to_thread(reprocess_run, db, run_id,
                                      max_iterations=iterations, tolerance=tolerance)
    except NothingToReprocess as e:
        raise NotFound(f"Run {run_id} cannot be re-processed: {e}.") from e
    except ReprocessError as e:
        # The attempt is audited too: who tried what, and why it failed.
        detail = {"iterations": iterations, "tolerance": tolerance, "error": str(e)}
        await db.run_write(lambda conn: store_users.audit(
            conn, user.name, "run.reprocess.failed", f"run:{run_id}", detail,
            ip=client_address(request)))
        raise Conflict(f"Re-processing run {run_id} failed: {e}") from e
    await db.run_write(lambda conn: store_users.audit(
        conn, user.name, "run.reprocess", f"run:{run_id}",
        {"iterations": new.options.max_iterations, "tolerance": new.options.tolerance},
        ip=client_address(request)))
    _, table = _solved(run)
    old_rows = {r.name: r for r in coefficient_rows(table)} if table else {}
    new_rows = coefficient_rows(new.verdicts)
    pairs = [(n, old_rows.get(n.name)) for n in new_rows]
    return request.app.state.templates.render(request, "_reprocess.html", {
        "pairs": pairs, "new": new.result, "original": run["result"] or {},
        "options": new.options, "checks": check_rows(new.verdicts),
        "gravity": new.stored.site.g, "run": run, "profile": new.profile,
    })


def _solved_rows(run: dict[str, Any]) -> list:
    _, table = _solved(run)
    return coefficient_rows(table) if table else []


@router.get("/compare")
def compare(
    request: Request, user: Engineer, run: QueryIds = [],  # noqa: B006
) -> Response:
    """Two runs' coefficients side by side, with the difference in units of its sigma."""
    if len(run) != 2:
        raise BadRequest("Choose exactly two runs to compare (tick two in a unit's history).")
    a, b = (_load_run(request, rid) for rid in run)
    rows_a, rows_b = _solved_rows(a), _solved_rows(b)
    if not rows_a or not rows_b:
        missing = a["id"] if not rows_a else b["id"]
        raise Conflict(f"Run {missing} has no coefficients to compare.")
    pairs = []
    for ra, rb in zip(rows_a, rows_b, strict=True):
        diff = None if ra.value is None or rb.value is None else rb.value - ra.value
        s2 = (ra.sigma or 0.0) ** 2 + (rb.sigma or 0.0) ** 2
        z = None if diff is None or s2 <= 0 else diff / s2 ** 0.5
        pairs.append({"a": ra, "b": rb, "diff": diff, "z": z})
    return request.app.state.templates.render(request, "compare.html", {
        "a": a, "b": b, "pairs": pairs})
