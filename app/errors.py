"""The app's small exception tree and the one handler that turns it into HTML or JSON.

Routes raise these; `install_error_handlers` renders them: JSON under /api/, an HTML error
page elsewhere (a bare fragment for htmx requests, so a failed swap shows the message in
place), and a redirect to /login for a missing session on a page.
"""

from __future__ import annotations

from typing import TYPE_CHECKING
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exception_handlers import (
    http_exception_handler,
    request_validation_exception_handler,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

if TYPE_CHECKING:
    from app.templating import Templates


class AppError(Exception):
    """Base of the errors a route raises on purpose; `status` is the HTTP status."""

    status = 500
    title = "Error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class BadRequest(AppError):
    status = 400
    title = "Invalid request"


class NotAuthenticated(AppError):
    status = 401
    title = "Login required"


class Forbidden(AppError):
    status = 403
    title = "Not allowed"


class CsrfError(Forbidden):
    title = "Form expired"


class NotFound(AppError):
    status = 404
    title = "Not found"


class Conflict(AppError):
    status = 409
    title = "Conflict"


class RateLimited(AppError):
    status = 429
    title = "Too many attempts"

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class StationUnavailable(AppError):
    status = 503
    title = "Station not available"


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith("/api/")


def install_error_handlers(app: FastAPI, templates: Templates) -> None:
    def render(request: Request, status: int, title: str, message: str) -> Response:
        if _wants_json(request):
            return JSONResponse({"error": {"status": status, "message": message}}, status)
        name = "_error.html" if request.headers.get("HX-Request") else "error.html"
        return templates.render(
            request, name, {"title": title, "message": message, "status": status},
            status_code=status,
        )

    async def on_app_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, AppError)
        if isinstance(exc, NotAuthenticated) and not _wants_json(request):
            target = "/login?next=" + quote(request.url.path, safe="/")
            if request.headers.get("HX-Request"):
                # htmx follows HX-Redirect with a full page load instead of swapping the login
                # page into a fragment.
                return HTMLResponse("", 401, headers={"HX-Redirect": target})
            return RedirectResponse(target, 303)
        response = render(request, exc.status, exc.title, exc.message)
        if isinstance(exc, RateLimited):
            response.headers["Retry-After"] = str(max(1, round(exc.retry_after_s)))
        return response

    async def on_http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        if _wants_json(request):
            # The API keeps FastAPI's documented error shapes (its OpenAPI says so).
            return await http_exception_handler(request, exc)
        message = str(exc.detail) if exc.detail else "The request could not be served."
        if exc.status_code == 404 and exc.detail in (None, "", "Not Found"):
            message = f"There is no page at {request.url.path}."
        return render(request, exc.status_code, "Error", message)

    async def on_validation_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        if _wants_json(request):
            return await request_validation_exception_handler(request, exc)
        parts = []
        for err in exc.errors():
            where = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query"))
            parts.append(f"{where}: {err.get('msg', 'invalid')}")
        return render(request, 400, "Invalid request", "; ".join(parts) or "invalid input")

    async def on_unexpected(request: Request, exc: Exception) -> Response:
        # Starlette logs the traceback; the user gets a page that says what to do.
        return render(request, 500, "Internal error",
                      f"The station hit an unexpected error ({type(exc).__name__}: {exc}). "
                      "It is logged; reload the page, and tell the engineer if it persists.")

    app.add_exception_handler(AppError, on_app_error)
    app.add_exception_handler(Exception, on_unexpected)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
