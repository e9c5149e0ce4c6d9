"""The fleet server (`srt-station fleet serve`): stations push runs in, clients read them.

    POST /ingest/v1/runs            a station's push (push token): multipart/form-data with
                                    `record` (JSON), `profile` (JSON), `recording` (.npz,
                                    optional) and `recording_sha256`; 201 stored, 200 already
                                    stored (same content), 409 conflicting content or
                                    another model of the unit, 403 a run of another
                                    station, 400/422 a malformed push (nothing stored)
    GET  /ingest/v1/runs/{id}/recording   the SHA-256 and size of the recording the fleet
                                    holds of the token's station's run `id`, made from the
                                    stored bytes (push token; what `db prune` asks); 404
                                    none held
    /api/v1/...                     the station's MES API (app/api/routes.py over
                                    fleet.history): runs with a `station` filter, records
                                    (ETag), coefficients, recordings (the very bytes the
                                    station pushed), a unit's runs from every station
    GET  /api/v1/trends             one parameter across the fleet, by station/model/time
    GET  /healthz                   the database answers
    GET  /login, /, /units/{serial}  the engineer's pages (a fleet user's login): the
                                    station's unit page with every station's runs

Errors are problem+json (the station API's app.api.problems); reads need a `read` token,
pushes a `push` token. Handlers call fleet.storage / fleet.ingest / fleet.history: no SQL
here.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from typing import Annotated, Any

import psycopg
import uvicorn
from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api.problems import ProblemRoute, problem_responses, use_problem_schema
from app.api.routes import build_api_router
from app.main import install_web
from app.middleware.errors import (
    BadRequest,
    Forbidden,
    NotAuthenticated,
    NotFound,
    ServiceUnavailable,
    Unprocessable,
    UnsupportedMediaType,
)
from app.middleware.ids import PathId
from app.middleware.read_timeout import timed_http
from app.pages import units
from app.settings import AppSettings
from fleet import ingest, pages, storage
from fleet.db import FleetDatabase, FleetDbError, check_offset, iso
from fleet.history import FleetHistory
from fleet.tokens import FleetToken, authenticate
from fleet.users import FleetAccounts
from station import __version__
from station.config import DEFAULT_REQUEST_TIMEOUT_S

_bearer = HTTPBearer(auto_error=False, scheme_name="FleetToken",
                     description="`Authorization: Bearer <token>` from "
                                 "`srt-station fleet token create NAME --scope push|read`.")


def _unauthorized(detail: str) -> NotAuthenticated:
    return NotAuthenticated(detail, title="Unauthorized",
                            headers={"WWW-Authenticate": 'Bearer realm="srt-fleet"'})


def _aware(value: datetime | None, name: str) -> datetime | None:
    if value is None:
        return None
    if value.tzinfo is None or value.utcoffset() is None:
        raise Unprocessable(f"{name} must carry a time zone, e.g. 2026-12-13T19:00:00Z")
    try:
        return check_offset(value, name).astimezone(UTC)
    except (OverflowError, ValueError) as e:
        raise Unprocessable(f"{name} is out of range: {e}") from e


#: The parts of a push (formats.md section 11); any other is refused.
_PARTS = ("record", "profile", "recording", "recording_sha256")

#: A push carries a run's recording: tens of MB for a full run.
PUSH_BODY_LIMIT = 512 * 1024 * 1024


def fleet_web_settings(**settings: Any) -> AppSettings:
    """The web settings of the fleet's pages (logins, cookies, limits: app/settings.py)."""
    return AppSettings(db_path=None, station_name="SRT fleet",
                       body_limits={"/ingest/v1/runs": PUSH_BODY_LIMIT}, **settings)


def create_fleet_app(db: FleetDatabase, web: AppSettings | None = None) -> FastAPI:
    """The fleet server: pushes, the station's /api/v1 over the fleet's history, and the
    engineer's pages with the station's logins, security and templates (`web`:
    fleet_web_settings() by default)."""
    app = FastAPI(title="SRT fleet server", version=__version__,
                  openapi_url="/api/v1/openapi.json", docs_url=None, redoc_url=None)
    history = FleetHistory(db)
    app.state.history = history
    install_web(app, web or fleet_web_settings(), FleetAccounts(db), fleet=True)
    app.include_router(units.history_router)
    app.include_router(pages.router)

    @contextlib.contextmanager
    def connection() -> Iterator[psycopg.Connection]:
        try:
            with db.connection() as conn:
                yield conn
        except (FleetDbError, psycopg.OperationalError) as e:
            raise ServiceUnavailable(f"{str(e).strip()}; retry later",
                                     kind="database-unavailable",
                                     title="Fleet database unavailable",
                                     headers={"Retry-After": "5"}) from e

    def token(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
              ) -> FleetToken:
        if credentials is None:
            raise _unauthorized("a fleet token is required: send `Authorization: Bearer "
                                "<token>`")
        with connection() as conn:
            found = authenticate(conn, credentials.credentials)
        if found is None:
            raise _unauthorized("the fleet token is wrong or revoked: ask the fleet's "
                                "admin for a valid one")
        return found

    def scoped(scope: str, doing: str) -> Callable[..., FleetToken]:
        # Dependencies local to this factory go in defaults: FastAPI resolves string
        # annotations in the module's globals, where these closures do not exist.
        def check(t: FleetToken = Depends(token)) -> FleetToken:  # noqa: B008
            if t.scope != scope:
                raise Forbidden(f"token {t.name!r} has scope {t.scope!r}; {doing} needs a "
                                f"{scope!r} token", kind="wrong-scope", title="Forbidden")
            return t
        return check

    push_token = scoped("push", "pushing runs")
    read_token = scoped("read", "reading the fleet's history")

    # -- ingest -------------------------------------------------------------------------

    pushes = APIRouter(route_class=ProblemRoute, tags=["ingest"])

    def store(station: str, parts: dict[str, bytes | None], sha: str | None,
              key: str | None) -> ingest.IngestResult:
        record = parts["record"]
        if record is None:
            raise ingest.IngestError("the push has no `record` part (the run's record)")
        pushed = ingest.parse_push(record, parts["profile"], parts["recording"], sha)
        with connection() as conn:
            return ingest.store_run(conn, station, pushed, key)

    @pushes.post("/runs", status_code=201, summary="Push one ended run (station)",
                 responses=problem_responses(400, 401, 403, 409, 415, 422, 503))
    async def push_run(
        request: Request, response: Response,
        t: FleetToken = Depends(push_token),  # noqa: B008
        idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
    ) -> dict[str, Any]:
        if not request.headers.get("content-type", "").startswith("multipart/form-data"):
            raise UnsupportedMediaType("a push is multipart/form-data with parts record, "
                                       "profile and recording (what `srt-station push` sends)")
        try:
            form = await request.form(max_files=len(_PARTS), max_fields=len(_PARTS))
        except StarletteHTTPException as e:  # the multipart parser's refusal
            raise BadRequest(f"the push's multipart body cannot be read: {e.detail}; a push "
                             f"is the parts {', '.join(_PARTS)}, each once") from None
        try:
            unknown = sorted({k for k in form if k not in _PARTS})
            repeated = sorted({k for k in form if len(form.getlist(k)) > 1})
            if unknown or repeated:
                raise ingest.IngestError(
                    f"the push has {'unknown' if unknown else 'repeated'} parts "
                    f"{', '.join(repr(k[:40]) for k in (unknown or repeated)[:5])}: a push is "
                    f"the parts {', '.join(_PARTS)}, each once")
            parts: dict[str, bytes | None] = {}
            for name in ("record", "profile", "recording"):
                v = form.get(name)
                parts[name] = (await v.read() if isinstance(v, UploadFile)
                               else v.encode("utf-8", "surrogatepass")
                               if isinstance(v, str) else None)
            sha = form.get("recording_sha256")
        finally:
            await form.close()
        # A refused push raises ingest.IngestError, answered as its problem.
        result = await run_in_threadpool(store, t.name, parts,
                                         sha if isinstance(sha, str) else None, idempotency_key)
        response.status_code = 201 if result.created else 200
        return result.as_dict()

    @pushes.get("/runs/{station_run_id}/recording",
                summary="The digest of a run's recording the fleet holds (station)",
                responses=problem_responses(401, 403, 404, 422, 503))
    def held_recording(station_run_id: PathId,
                       t: FleetToken = Depends(push_token),  # noqa: B008
                       ) -> dict[str, Any]:
        with connection() as conn:
            held = storage.station_recording(conn, t.name, station_run_id)
        if held is None:
            raise NotFound(f"the fleet holds no recording of run {station_run_id} of station "
                           f"{t.name!r}: push it first (`srt-station push`)")
        # Made from the bytes stored, not the digest stored at the push: the copy is there.
        return {"station": t.name, "station_run_id": station_run_id,
                "sha256": hashlib.sha256(held.data).hexdigest(), "size": len(held.data)}

    # -- reads --------------------------------------------------------------------------

    # The station's /api/v1, endpoint for endpoint, over the fleet's history.
    def check_read(secret: str) -> FleetToken | None:
        with connection() as conn:
            found = authenticate(conn, secret)
        if found is not None and found.scope != "read":
            raise Forbidden(f"token {found.name!r} has scope {found.scope!r}; reading the "
                            "fleet's history needs a 'read' token",
                            kind="wrong-scope", title="Forbidden")
        return found

    mes = build_api_router(history, check_read, realm="srt-fleet")

    api = APIRouter(route_class=ProblemRoute, tags=["fleet"],
                    dependencies=[Depends(read_token)])

    @api.get("/trends", summary="One parameter across the fleet, by station/model and time",
             responses=problem_responses(401, 403, 422, 503))
    def get_trend(
        param: Annotated[str, Query(min_length=1, max_length=32)],
        by: Annotated[str, Query(pattern="^(station|model|fleet)$")] = "fleet",
        bucket: Annotated[str, Query(pattern="^(day|week|month)$")] = "week",
        since: Annotated[datetime | None, Query()] = None,
        until: Annotated[datetime | None, Query()] = None,
        model: Annotated[str | None, Query(max_length=200)] = None,
        station: Annotated[str | None, Query(max_length=200)] = None,
    ) -> dict[str, Any]:
        with connection() as conn:
            tr = storage.trend(conn, param, by=by, bucket=bucket,  # type: ignore[arg-type]
                               since=_aware(since, "since"), until=_aware(until, "until"),
                               model=model, station=station)
        return {"param": tr.param, "by": tr.by, "bucket": tr.bucket, "n_runs": tr.n_runs,
                "series": [{"group": s.group, "points": [
                    {"start": iso(p.start),
                     "n": p.n, "mean": p.mean, "std": p.std, "min": p.min, "max": p.max,
                     "mean_sigma": p.mean_sigma} for p in s.points]} for s in tr.series]}

    app.include_router(pushes, prefix="/ingest/v1")
    app.include_router(mes, prefix="/api/v1")
    app.include_router(api, prefix="/api/v1")
    use_problem_schema(app)

    @app.get("/healthz", include_in_schema=False)
    def healthz() -> dict[str, str]:
        with connection() as conn:
            conn.execute("SELECT 1")
        return {"status": "ok"}

    return app


def serve_fleet(db: FleetDatabase, host: str, port: int,
                on_ready: Callable[[int], None] | None = None, *,
                behind_tls: bool = False, trusted_proxies: tuple[str, ...] = (),
                request_timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S) -> None:
    """Serve until SIGINT/SIGTERM; `on_ready(port)` once listening (`port=0` picks one).
    `behind_tls`: Secure session cookies and HSTS, for a server behind a TLS proxy, whose
    address goes in `trusted_proxies` (app/middleware/peer.py). A request whose headers and
    body take longer than `request_timeout_s` to arrive is dropped
    (app/middleware/read_timeout.py)."""
    web = fleet_web_settings(cookie_secure=behind_tls, behind_tls=behind_tls,
                             trusted_proxies=trusted_proxies, request_timeout_s=request_timeout_s)
    config = uvicorn.Config(create_fleet_app(db, web), host=host, port=port,
                            log_level="warning", access_log=False, lifespan="off",
                            http=timed_http(web.request_timeout_s))
    server = uvicorn.Server(config)

    async def main() -> None:
        task = asyncio.create_task(server.serve())
        while not server.started and not task.done():
            await asyncio.sleep(0.02)
        if server.started and on_ready is not None:
            on_ready(int(server.servers[0].sockets[0].getsockname()[1]))
        await task

    asyncio.run(main())


_URL_ENV = "SRT_FLEET_SERVE_DATABASE"
_POOL_ENV = "SRT_FLEET_SERVE_POOL"
_WEB_ENV = "SRT_FLEET_SERVE_WEB"


def app_from_environment() -> FastAPI:
    """The app of one of `serve_fleet_processes`' worker processes: each its own pool."""
    from fleet.db import open_fleet

    web = json.loads(os.environ.get(_WEB_ENV, "{}"))
    behind_tls = bool(web.get("behind_tls", False))
    return create_fleet_app(
        open_fleet(os.environ[_URL_ENV], max_size=int(os.environ.get(_POOL_ENV, "10")),
                   upgrade=False),
        fleet_web_settings(cookie_secure=behind_tls, behind_tls=behind_tls,
                           trusted_proxies=tuple(web.get("trusted_proxies", ()))))


def serve_fleet_processes(url: str, host: str, port: int, processes: int,
                          pool_size: int, *, behind_tls: bool = False,
                          trusted_proxies: tuple[str, ...] = (),
                          request_timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S) -> None:
    """Serve from `processes` worker processes on one port (uvicorn's supervisor), for a
    host with cores to spare: a request is Python work, one process uses one core."""
    os.environ[_WEB_ENV] = json.dumps({"behind_tls": behind_tls,
                                       "trusted_proxies": list(trusted_proxies)})
    os.environ[_URL_ENV] = url
    os.environ[_POOL_ENV] = str(pool_size)
    uvicorn.run("fleet.server:app_from_environment", factory=True, host=host, port=port,
                workers=processes, log_level="warning", access_log=False, lifespan="off",
                http=timed_http(request_timeout_s))
