"""The /api/v1 endpoints: runs, run records, unit histories, coefficients, recordings."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.api.cursor import Cursor, CursorError
from app.api.etag import record_response
from app.api.problems import ProblemRoute, problem_responses
from app.api.schemas import (
    Outcome,
    RepeatabilityTable,
    RunCoefficients,
    RunPage,
    RunRecord,
    UnitHistory,
)
from app.middleware.downloads import attachment
from app.middleware.errors import (
    AppError,
    BadRequest,
    Conflict,
    NotAuthenticated,
    NotFound,
    ServiceUnavailable,
    Unprocessable,
)
from app.presenters.certificate import certificate_pdf, load_certificate, pdf_filename
from app.presenters.pdf import PdfUnavailable
from app.presenters.recordings import digest_header
from station.certificate import NoCertificate
from station.history import (
    HistoryError,
    Missing,
    RunFilter,
    RunHistory,
    StationHistory,
    Unavailable,
    Unreadable,
)
from station.mes.coefficient_table import (
    CoefficientTableError,
    coefficient_table,
    table_to_csv,
)
from station.mes.records import record_etag
from station.repeatability import repeatability
from station.serials import SERIAL_PATTERN, serial_problem
from station.store import Database
from station.store.runs import RunNotOfUnit, RunSelectionError, unit_solved_tables
from station.store.tokens import authenticate

MAX_LIMIT = 500
DEFAULT_LIMIT = 50
_RUN_ID = Path(ge=1, le=2**63 - 1, description="Run id.")
#: The serial rule in the OpenAPI document; the route checks it (_checked_serial), so that a
#: client is told the rule in words rather than the regex.
_SERIAL_SCHEMA = {"pattern": f"^{SERIAL_PATTERN}$"}
_SERIAL = Path(min_length=1, max_length=64, description="Serial number.",
               json_schema_extra=_SERIAL_SCHEMA)
_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="ApiToken",
    description="`Authorization: Bearer <token>`; create one with `srt-station token create` "
                "(on a fleet server: `srt-station fleet token create NAME --scope read`).",
)


def unauthorized(detail: str, error: str | None = None, realm: str = "srt-station"
                 ) -> NotAuthenticated:
    challenge = f'Bearer realm="{realm}"'
    if error:
        challenge += f', error="{error}"'
    return NotAuthenticated(detail, title="Unauthorized", headers={"WWW-Authenticate": challenge})


def _checked_serial(serial: str) -> str:
    """`serial` when it keeps the serial rule (station/serials.py), else a 422 problem."""
    problem = serial_problem(serial)
    if problem:
        raise Unprocessable(f"serial: {problem}")
    return serial


def _utc(value: datetime, name: str) -> datetime:
    """`value` in UTC to the millisecond, the precision of stored times; 422 when it has
    no time zone or is out of range."""
    if value.tzinfo is None or value.utcoffset() is None:
        raise Unprocessable(f"{name} must carry a time zone, e.g. 2026-12-13T19:00:00Z")
    try:
        utc = value.astimezone(UTC)
    except (OverflowError, ValueError) as e:
        raise Unprocessable(f"{name} is out of range: {e}") from e
    return utc.replace(microsecond=utc.microsecond // 1000 * 1000)


def station_api_router(db: Database) -> APIRouter:
    """The station's /api/v1 (mount with `prefix="/api/v1"`): its history, its API tokens
    and the certificate, which only a station makes."""

    def check_token(secret: str) -> object | None:
        return authenticate(db, secret)

    router = build_api_router(StationHistory(db), check_token)
    _add_certificate(router, db)
    _add_repeatability(router, db)
    return router


def _history_problem(e: HistoryError) -> AppError:
    if isinstance(e, Missing):
        return NotFound(str(e))
    if isinstance(e, Unavailable):
        return ServiceUnavailable(str(e), kind="database-unavailable",
                                  title="Database unavailable", headers={"Retry-After": "5"})
    if isinstance(e, Unreadable):
        return AppError(str(e), kind="bad-recording", title="Stored raw data unreadable")
    return AppError(str(e), kind="history-error", title="Stored history unreadable")


def build_api_router(history: RunHistory, check_token: Callable[[str], object | None],
                     realm: str = "srt-station") -> APIRouter:
    """The /api/v1 router over `history` (station.history), the same endpoints on a
    station and on the fleet server. `check_token(secret)` returns the token or None
    (401); it may raise an `AppError` of its own (403 for a token of the wrong scope)."""

    def require_token(
        credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    ) -> object:
        if credentials is None:
            raise unauthorized("an API token is required: send `Authorization: Bearer "
                               "<token>`", realm=realm)
        try:
            token = check_token(credentials.credentials)
        except HistoryError as e:
            raise _history_problem(e) from e
        if token is None:
            raise unauthorized(
                "the API token is wrong or revoked: ask an admin for a valid token",
                "invalid_token", realm=realm,
            )
        return token

    def read(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except HistoryError as e:
            raise _history_problem(e) from e

    # On the router: every endpoint needs the token, and OpenAPI says so for each.
    router = APIRouter(
        route_class=ProblemRoute, tags=["mes"], dependencies=[Depends(require_token)]
    )

    @router.get(
        "/runs",
        operation_id="listRuns",
        response_model=RunPage,
        summary="List runs",
        description=(
            "Runs newest first; with `since`, oldest first from `since` on (for a client that "
            "follows new results). Pages are keyset-paginated: pass `next_cursor` back as "
            "`cursor` with the same filters; runs inserted meanwhile are neither skipped nor "
            "repeated. `since`/`until` compare with the run's start time (`started_at`), "
            "which never changes; a run is listed from its start, with `status` `running` "
            "until it ends (an interrupted run resumed later ends after runs that started "
            "after it), so a client that follows results re-reads unfinished runs by id or "
            "takes them from the push."
        ),
        responses=problem_responses(400, 401, 422),
    )
    def get_runs(
        since: Annotated[
            datetime | None,
            Query(description="Only runs started at or after this time (ISO-8601, with zone)."),
        ] = None,
        until: Annotated[
            datetime | None,
            Query(description="Only runs started before this time (ISO-8601, with zone)."),
        ] = None,
        outcome: Annotated[
            Outcome | None, Query(description="Only runs with this outcome.")
        ] = None,
        serial: Annotated[
            str | None, Query(min_length=1, max_length=64, description="Only this unit's runs.",
                              json_schema_extra=_SERIAL_SCHEMA)
        ] = None,
        station: Annotated[
            str | None,
            Query(min_length=1, max_length=200,
                  description="Only the runs of the station with this name (on a fleet "
                              "server: one of its stations)."),
        ] = None,
        cursor: Annotated[
            str | None,
            Query(
                max_length=512,
                pattern=r"^[A-Za-z0-9_-]+$",
                description="`next_cursor` of the previous page (opaque).",
            ),
        ] = None,
        limit: Annotated[int, Query(ge=1, le=MAX_LIMIT, description="Page size.")] = DEFAULT_LIMIT,
    ) -> dict[str, Any]:
        direction = "asc" if since is not None else "desc"
        after = None
        if cursor is not None:
            try:
                c = Cursor.decode(cursor)
            except CursorError as e:
                raise BadRequest(str(e), kind="bad-cursor", title="Bad cursor") from e
            if c.direction != direction:
                raise BadRequest(
                    "the cursor belongs to a listing "
                    + ("with" if c.direction == "asc" else "without")
                    + " `since`: repeat the filters of the first page",
                    kind="bad-cursor", title="Bad cursor",
                )
            after = (c.started_at, c.run_id)
        flt = RunFilter(
            since=None if since is None else _utc(since, "since"),
            until=None if until is None else _utc(until, "until"),
            outcome=outcome,
            serial=None if serial is None else _checked_serial(serial),
            station=station,
        )
        rows = read(history.list_runs, flt, direction=direction, after=after, limit=limit + 1)
        more = len(rows) > limit
        rows = rows[:limit]
        next_cursor = None
        if rows and (more or direction == "asc"):
            last = rows[-1]
            next_cursor = Cursor(last["started_at"], int(last["id"]), direction).encode()
        elif not rows and direction == "asc" and cursor is not None:
            next_cursor = cursor  # nothing new yet: poll again from the same place
        return {
            "runs": rows,
            "next_cursor": next_cursor,
            "limit": limit,
        }

    def _record(run_id: int) -> dict[str, Any]:
        record = read(history.run_record, run_id)
        if record is None:
            raise NotFound(f"there is no run {run_id}")
        return record

    @router.get(
        "/runs/{run_id}",
        operation_id="getRun",
        response_model=RunRecord,
        summary="A run's full record",
        description=(
            "Unit, station, operator, software and configuration version, limits version, "
            "timestamps, outcome and reasons, every SRT parameter with value, sigma, limit "
            "and verdict, per-sequence measurements and quality. Carries a strong `ETag`; "
            "send it back in `If-None-Match` to get 304 when nothing changed."
        ),
        responses=problem_responses(304, 401, 404, 422),
    )
    def get_run(
        run_id: Annotated[int, _RUN_ID],
        response: Response,
        if_none_match: Annotated[str | None, Header()] = None,
    ) -> Any:
        record = _record(run_id)
        return record_response(record, record_etag(record), if_none_match, response)

    @router.get(
        "/units/{serial}",
        operation_id="getUnit",
        response_model=UnitHistory,
        summary="A unit's history",
        description=(
            "The unit, all its runs (newest first; on a fleet server, from every station) "
            "and its current approved coefficients."
        ),
        responses=problem_responses(401, 404, 422),
    )
    def get_unit(
        serial: Annotated[str, _SERIAL],
    ) -> dict[str, Any]:
        unit = read(history.unit_history, _checked_serial(serial))
        if unit is None:
            raise NotFound(f"there is no unit with serial {serial!r}")
        return unit

    @router.get(
        "/runs/{run_id}/coefficients",
        operation_id="getRunCoefficients",
        response_model=RunCoefficients,
        summary="A run's coefficient set",
        description=(
            "The coefficients the run solved. With `Accept: text/csv`: a flat table "
            "`name,value,sigma,unit,parameter,verdict` for loading into the IMU (names "
            "`triad.quantity.axes`, e.g. `gyro.matrix.xy`; values as shortest exact decimal "
            "text; the SRT parameter behind each entry and its verdict as the run judged it)."
        ),
        responses={
            200: {"content": {"text/csv": {"schema": {"type": "string"}}}},
            **problem_responses(401, 404, 422, 500),
        },
    )
    def get_coefficients(
        run_id: Annotated[int, _RUN_ID], request: Request
    ) -> Any:
        record = _record(run_id)
        cset = record["coefficient_set"]
        if cset is None:
            raise NotFound(f"run {run_id} has no coefficient set (status {record['status']})")
        sigma = {p["name"]: p["sigma"] for p in cset["parameters"]}
        verdicts = {p["name"]: p["verdict"] for p in cset["parameters"]}
        try:
            table = coefficient_table(cset["values"], sigma, verdicts)
        except CoefficientTableError as e:
            raise AppError(f"run {run_id}: {e}", kind="bad-coefficients",
                           title="Stored coefficients unreadable") from e
        if "text/csv" in request.headers.get("accept", ""):
            return Response(
                table_to_csv(table),
                media_type="text/csv; charset=utf-8",
                headers=attachment(f"run-{run_id}-coefficients.csv"),
            )
        return {"run_id": run_id, "serial": record["serial"], "coefficient_set": cset,
                "table": table}

    @router.get(
        "/runs/{run_id}/recording",
        operation_id="getRunRecording",
        summary="A run's raw data as a recording (.npz)",
        description=(
            "The raw IMU increments of the run's calibration sequences as a recording file, "
            "version 1 (a NumPy .npz; see the station's docs/formats.md section 1). "
            "`srt-station process FILE` processes it offline."
        ),
        response_class=Response,
        responses={
            200: {
                "content": {
                    "application/octet-stream": {
                        "schema": {"type": "string", "format": "binary"}
                    }
                }
            },
            **problem_responses(401, 404, 422, 500),
        },
    )
    def get_recording(run_id: Annotated[int, _RUN_ID]) -> Response:
        rec = read(history.recording, run_id)
        return Response(
            rec.body,
            media_type="application/octet-stream",
            headers={**attachment(rec.filename),
                     "ETag": f'"{hashlib.sha256(rec.body).hexdigest()}"',
                     **digest_header(rec.body)},
        )

    return router


def _add_certificate(router: APIRouter, db: Database) -> None:
    @router.get(
        "/runs/{run_id}/certificate",
        operation_id="getRunCertificate",
        summary="A run's calibration certificate (PDF)",
        description=(
            "The calibration certificate of a run that ended with a result (PASS or FAIL), "
            "as PDF on A4: unit, station, site, fixture, operator and approver, dates, "
            "profile and limits version, software, the recording's SHA-256, every "
            "coefficient with sigma, limit and verdict as the run stored them, noise "
            "figures where measured, the outcome and the approval. The same document as "
            "the station's page /runs/{id}/certificate. 404 when the run has no result "
            "(running, interrupted, aborted, or ended before its coefficients were solved): "
            "`detail` says which."
        ),
        response_class=Response,
        responses={
            200: {"content": {"application/pdf": {"schema": {"type": "string",
                                                              "format": "binary"}}}},
            **problem_responses(401, 404, 422, 503),
        },
    )
    def get_certificate(run_id: Annotated[int, _RUN_ID], request: Request) -> Response:
        cert = load_certificate(db, run_id)
        if cert is None:
            raise NotFound(f"there is no run {run_id}")
        if isinstance(cert, NoCertificate):
            raise NotFound(cert.why)
        try:
            body = certificate_pdf(request, cert)
        except PdfUnavailable as e:
            raise ServiceUnavailable(f"this station cannot make PDF files: {e}",
                                     title="PDF not available") from e
        return Response(body, media_type="application/pdf",
                        headers=attachment(pdf_filename(cert)))


def _add_repeatability(router: APIRouter, db: Database) -> None:
    @router.get(
        "/units/{serial}/repeatability",
        operation_id="getUnitRepeatability",
        response_model=RepeatabilityTable,
        summary="A unit's repeatability over chosen runs",
        description=(
            "Per parameter, over the runs given: the mean and the standard deviation of the "
            "values across the runs, the mean sigma the runs reported and the ratio of the "
            "two (near 1: the sigma is honest), with the ratio's two-sigma tolerance for that "
            "many runs, 2 / sqrt(2 (n - 1)). The same table as the engineer's page "
            "/units/{serial}/repeatability. SI units; each row names its display unit."
        ),
        responses=problem_responses(401, 404, 409, 422),
    )
    def get_repeatability(
        serial: Annotated[str, _SERIAL],
        runs: Annotated[str, Query(
            min_length=3, max_length=4000, pattern=r"^[1-9]\d{0,17}(,[1-9]\d{0,17})+$",
            description="Comma-separated ids of two or more of the unit's runs, e.g. 1,2,3 "
                        "(each once).")],
    ) -> dict[str, Any]:
        ids = [int(r) for r in runs.split(",")]  # the pattern keeps them below 2**63
        with db.read() as conn:
            try:
                tables = unit_solved_tables(conn, _checked_serial(serial), ids)
            except RunNotOfUnit as e:
                raise NotFound(f"runs: {e}") from e
            except RunSelectionError as e:
                raise Conflict(f"runs: {e}") from e
        if tables is None:
            raise NotFound(f"there is no unit with serial {serial!r}")
        return repeatability(tables).as_dict()
