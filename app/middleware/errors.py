"""The one vocabulary of HTTP errors, and the handlers that render it.

Routes (pages, /api/v1 and the fleet's API alike) raise an `AppError`: its class says the
HTTP status and the problem kind, its message what is wrong and what to do. Under /api/ it
is answered as problem+json (RFC 9457, `problem_response`; the API's routes do it in the
route itself, app/api/problems.py: `ProblemRoute`), elsewhere as an HTML error page (a bare
fragment for htmx requests, so a failed swap shows the message in place), and a missing
session on a page is a redirect to /login. What no route raises on purpose (unknown paths
and methods, refused bodies, invalid input) is put into the same vocabulary by status
(`error_for_status`). An unexpected error is rendered by `ErrorPages.unexpected` from the
middleware in app/middleware/incident.py: a reference id, never its internals.
"""

from __future__ import annotations

from http import HTTPStatus
from typing import Any, Protocol
from urllib.parse import quote

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM_MEDIA_TYPE = "application/problem+json"
PROBLEM_BASE = "https://srt-station.invalid/problems/"


class AppError(Exception):
    """An error a route raises on purpose. The class gives the HTTP `status`, the problem
    `kind` (the last part of the problem's `type`) and a `title`; one raise may name a
    more precise kind or title (`NotFound(msg, kind="...")`) and headers of its own."""

    status = 500
    kind = "internal-error"
    title = "Internal error"

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        kind: str | None = None,
        title: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        if status is not None:
            self.status = status
        if kind is not None:
            self.kind = kind
        if title is not None:
            self.title = title
        self.headers = dict(headers or {})


class BadRequest(AppError):
    status = 400
    kind = "invalid-request"
    title = "Invalid request"


class NotAuthenticated(AppError):
    status = 401
    kind = "unauthorized"
    title = "Login required"


class Forbidden(AppError):
    status = 403
    kind = "forbidden"
    title = "Not allowed"


class CsrfError(Forbidden):
    title = "Form expired"


class NotFound(AppError):
    status = 404
    kind = "not-found"
    title = "Not found"


class MethodNotAllowed(AppError):
    status = 405
    kind = "method-not-allowed"
    title = "Method not allowed"


class NotAcceptable(AppError):
    status = 406
    kind = "not-acceptable"
    title = "Not acceptable"


class Conflict(AppError):
    status = 409
    kind = "conflict"
    title = "Conflict"


class TooLarge(AppError):
    status = 413
    kind = "too-large"
    title = "Request too large"


class UnsupportedMediaType(AppError):
    status = 415
    kind = "unsupported-media-type"
    title = "Unsupported media type"


class Unprocessable(AppError):
    status = 422
    kind = "invalid-request"
    title = "Invalid request"


class RateLimited(AppError):
    status = 429
    kind = "rate-limited"
    title = "Too many attempts"

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message, headers={"Retry-After": str(max(1, round(retry_after_s)))})
        self.retry_after_s = retry_after_s


class ServiceUnavailable(AppError):
    status = 503
    kind = "unavailable"
    title = "Not available"


class StationUnavailable(ServiceUnavailable):
    title = "Station not available"


#: The problem kind of each status, for errors no route raised on purpose.
_KIND_OF_STATUS = {cls.status: cls.kind for cls in (
    AppError, BadRequest, NotAuthenticated, Forbidden, NotFound, MethodNotAllowed,
    NotAcceptable, Conflict, TooLarge, UnsupportedMediaType, Unprocessable, RateLimited,
    ServiceUnavailable,
)}


def error_for_status(
    status: int, title: str, message: str, headers: dict[str, str] | None = None
) -> AppError:
    """The error of this vocabulary for a status no route chose (an unknown path or method,
    a refused body, invalid input): the kind of its status, the given title and message."""
    return AppError(message, status=status, kind=_KIND_OF_STATUS.get(status, "error"),
                    title=title, headers=headers)


class Problem(BaseModel):
    """An error: `type` names the kind, `detail` says what is wrong and what to do."""

    type: str = Field(description="URI naming the kind of problem.")
    title: str = Field(description="Short summary of the kind of problem.")
    status: int = Field(description="HTTP status code.")
    detail: str = Field(description="What is wrong in this request, and what to do about it.")


def problem_response(error: AppError) -> JSONResponse:
    """`error` as application/problem+json, for machine clients."""
    body = Problem(type=PROBLEM_BASE + error.kind, title=error.title, status=error.status,
                   detail=error.message)
    return JSONResponse(body.model_dump(), status_code=error.status,
                        media_type=PROBLEM_MEDIA_TYPE, headers=error.headers)


def wants_problem(request: Request) -> bool:
    return request.url.path.startswith("/api/")


class PageRenderer(Protocol):
    """What renders the HTML error pages (app/presenters/templating.py: `Templates`)."""

    def render(self, request: Request, name: str, context: dict[str, Any] | None = None, *,
               status_code: int = 200, headers: dict[str, str] | None = None) -> Response: ...


class ErrorPages:
    """Renders an error for a person (an HTML page, or a fragment for htmx) or, under
    /api/, for a machine (application/problem+json)."""

    def __init__(self, templates: PageRenderer) -> None:
        self.templates = templates

    def render_error(self, request: Request, error: AppError) -> Response:
        if wants_problem(request):
            return problem_response(error)
        name = "_error.html" if request.headers.get("HX-Request") else "error.html"
        return self.templates.render(
            request, name,
            {"title": error.title, "message": error.message, "status": error.status},
            status_code=error.status, headers=error.headers or None,
        )

    def render(self, request: Request, status: int, title: str, message: str) -> Response:
        """An error no route chose, by its status (the body limit's refusals)."""
        return self.render_error(request, error_for_status(status, title, message))

    def unexpected(self, request: Request, reference: str) -> Response:
        """The answer to an unexpected error: its reference, never its internals (paths,
        SQL, data); the log has the traceback under the same reference."""
        return self.render_error(request, AppError(
            f"The station hit an unexpected error (reference {reference}). Reload the "
            "page; if it happens again, give the reference to the station's engineer."))


def _phrase(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def install_error_handlers(app: FastAPI, pages: ErrorPages) -> None:
    async def on_app_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, AppError)
        if isinstance(exc, NotAuthenticated) and not wants_problem(request):
            target = "/login?next=" + quote(request.url.path, safe="/")
            if request.headers.get("HX-Request"):
                # htmx follows HX-Redirect with a full page load instead of swapping the login
                # page into a fragment.
                return HTMLResponse("", 401, headers={"HX-Redirect": target})
            return RedirectResponse(target, 303)
        return pages.render_error(request, exc)

    async def on_http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        status = exc.status_code
        title = _phrase(status)
        message = str(exc.detail) if exc.detail and exc.detail != title else \
            "The request could not be served."
        if status == 404 and exc.detail in (None, "", title):
            message = (f"There is no resource at {request.url.path}: the API's paths are in "
                       "/api/v1/openapi.json." if wants_problem(request) else
                       f"There is no page at {request.url.path}.")
        elif status == 405:
            message = f"{request.url.path} does not answer {request.method} requests."
        # Allow of a 405, ...
        return pages.render_error(request, error_for_status(status, title, message,
                                                            dict(exc.headers or {})))

    async def on_validation_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        errors = exc.errors()
        if errors and all(err.get("loc", ("",))[0] == "path" for err in errors):
            # A path whose id is not a number in range names nothing there is.
            return pages.render_error(
                request, NotFound(f"There is no page at {request.url.path}."))
        parts = []
        for err in errors:
            where = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body", "query"))
            parts.append(f"{where}: {err.get('msg', 'invalid')}")
        return pages.render_error(request, Unprocessable("; ".join(parts) or "invalid input"))

    app.add_exception_handler(AppError, on_app_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
