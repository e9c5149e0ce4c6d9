"""The app's small exception tree and the handlers that turn it into HTML or problems.

Routes raise these; `install_error_handlers` renders them with `ErrorPages`:
problem+json under /api/ (for unknown paths and methods too), an HTML error page
elsewhere (a bare fragment for htmx requests, so a failed swap shows the message in
place), and a redirect to /login for a missing session on a page. An unexpected error is
rendered by `ErrorPages.unexpected` from the middleware in app/middleware/incident.py: a reference
id, never its internals.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import TYPE_CHECKING
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api.problems import ApiProblem, problem_response

if TYPE_CHECKING:
    from app.presenters.templating import Templates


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


class Unprocessable(AppError):
    status = 422
    title = "Invalid request"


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


#: The problem `type` of each status for errors raised outside the API's own routes
#: (unknown paths and methods, refused bodies, unexpected errors).
PROBLEM_KINDS = {
    400: "invalid-request", 401: "unauthorized", 403: "forbidden", 404: "not-found",
    405: "method-not-allowed", 406: "not-acceptable", 409: "conflict",
    413: "too-large", 415: "unsupported-media-type", 422: "invalid-request",
    429: "rate-limited", 500: "internal-error", 503: "unavailable",
}


class ErrorPages:
    """Renders an error for a person (an HTML page, or a fragment for htmx) or, under
    /api/, for a machine (application/problem+json)."""

    def __init__(self, templates: Templates) -> None:
        self.templates = templates

    def render(self, request: Request, status: int, title: str, message: str) -> Response:
        if _wants_json(request):
            kind = PROBLEM_KINDS.get(status, "error")
            return problem_response(ApiProblem(status, kind, title, message))
        name = "_error.html" if request.headers.get("HX-Request") else "error.html"
        return self.templates.render(
            request, name, {"title": title, "message": message, "status": status},
            status_code=status,
        )

    def unexpected(self, request: Request, reference: str) -> Response:
        """The answer to an unexpected error: its reference, never its internals (paths,
        SQL, data); the log has the traceback under the same reference."""
        return self.render(
            request, 500, "Internal error",
            f"The station hit an unexpected error (reference {reference}). Reload the "
            "page; if it happens again, give the reference to the station's engineer.")


def _phrase(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def install_error_handlers(app: FastAPI, pages: ErrorPages) -> None:
    render = pages.render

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
        status = exc.status_code
        title = _phrase(status)
        message = str(exc.detail) if exc.detail and exc.detail != title else \
            "The request could not be served."
        if status == 404 and exc.detail in (None, "", title):
            message = (f"There is no resource at {request.url.path}: the API's paths are in "
                       "/api/v1/openapi.json." if _wants_json(request) else
                       f"There is no page at {request.url.path}.")
        elif status == 405:
            message = f"{request.url.path} does not answer {request.method} requests."
        response = render(request, status, title, message)
        for key, value in (exc.headers or {}).items():  # Allow of a 405, ...
            response.headers.setdefault(key, value)
        return response

    async def on_validation_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        errors = exc.errors()
        if errors and all(err.get("loc", ("",))[0] == "path" for err in errors):
            # A path whose id is not a number in range names nothing there is.
            return render(request, 404, "Not found", f"There is no page at {request.url.path}.")
        parts = []
        for err in errors:
            where = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query"))
            parts.append(f"{where}: {err.get('msg', 'invalid')}")
        return render(request, 422, "Invalid request", "; ".join(parts) or "invalid input")

    app.add_exception_handler(AppError, on_app_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
