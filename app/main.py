"""The app factory: `create_app(settings, station=..., db=...)` builds the whole web station.

Everything the app uses is handed in or built here from `settings`, so tests give it a
temporary database and a station running on the simulators, and `srt-station serve`
gives it the real ones.
"""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.middleware.accounts import Accounts, StationAccounts
from app.middleware.body_limit import BodyLimit
from app.middleware.errors import ErrorPages, install_error_handlers
from app.middleware.incident import UnexpectedErrors
from app.middleware.ratelimit import LoginLimiter, PasswordGate
from app.middleware.security_headers import SecurityHeaders
from app.presenters.pdf import PdfRenderer
from app.presenters.templating import Templates
from app.settings import AppSettings
from station.history import StationHistory
from station.store import Database, open_database

if TYPE_CHECKING:
    from station.runner.service import StationService


def create_app(
    settings: AppSettings,
    *,
    station: StationService | None = None,
    db: Database | None = None,
) -> FastAPI:
    """The web station. Without `station` the pages that run units say the station is not
    available (history and administration still work); without `db` the database at
    `settings.db_path` is opened (and migrated), and closed when the app shuts down."""
    owns_db = db is None
    if db is None and settings.db_path is None:
        raise ValueError("create_app needs a station database: give db= or settings.db_path")
    database = db if db is not None else open_database(settings.db_path)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> Any:
        try:
            yield
        finally:
            if owns_db:
                database.close()

    app = FastAPI(
        title="SRT calibration station",
        lifespan=lifespan,
        # FastAPI's interactive docs load Swagger UI from a CDN, which the station never
        # does: the OpenAPI document itself is served, for the MES and for tools.
        docs_url=None,
        redoc_url=None,
        openapi_url="/api/v1/openapi.json",
    )
    app.state.db = database
    app.state.station = station
    app.state.history = StationHistory(database)
    app.state.pdf = PdfRenderer(settings.static_dir)
    install_web(app, settings, StationAccounts(database))

    from app.pages import admin, certificate, live, operator, runs, trends, units

    for module in (operator, live, units, runs, certificate, trends, admin):
        app.include_router(module.router)

    # The MES API is the api engineer's package; imported here so that app/api may depend
    # on app.* helpers without an import cycle at module load.
    from app.api import station_api_router

    app.include_router(station_api_router(database), prefix="/api/v1")
    return app


def install_web(app: FastAPI, settings: AppSettings, accounts: Accounts, *,
                fleet: bool = False) -> Templates:
    """What every web server of the project has, the station and the fleet alike: the
    templates, logins (`accounts`: app/middleware/accounts.py) with their rate limits, the error
    pages and problems, the body limit, the security and no-store headers, /static and
    /login. `fleet` tells the templates to leave out what only a station has."""
    templates = Templates(settings.templates_dir,
                          {"station_name": settings.station_name, "fleet": fleet})
    app.state.settings = settings
    app.state.templates = templates
    app.state.accounts = accounts
    app.state.login_limiter = LoginLimiter(
        {"user": settings.login_max_failures, "ip": settings.login_max_failures_per_address},
        settings.login_window_s)
    app.state.password_gate = PasswordGate(settings.password_check_slots)

    pages = ErrorPages(templates)
    install_error_handlers(app, pages)
    # Middleware added last runs first. The body limit sees every request before routing,
    # authentication and form parsing; an unexpected error becomes a page with a reference;
    # the security and no-store headers go on every answer, those two included.
    app.add_middleware(BodyLimit, render=pages.render, default_limit=settings.body_limit,
                       limits=settings.body_limits)
    app.add_middleware(UnexpectedErrors, render=pages.unexpected)
    app.add_middleware(SecurityHeaders, hsts=settings.behind_tls)
    app.mount("/static", StaticFiles(directory=settings.static_dir), name="static")

    from app.pages import login

    app.include_router(login.router)
    return templates
