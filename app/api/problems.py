"""Errors of /api/v1 as RFC 9457 problem details (`application/problem+json`).

The API's routes use `ProblemRoute`, which turns the app's errors (`AppError`,
app/middleware/errors.py, the one vocabulary of pages and API), request validation errors
and unexpected errors into problem responses inside the route itself, so the router gives
machine clients problem+json in any app it is mounted in. In the web station the app's own
handlers (app/middleware/errors.py) answer with problems too for what never reaches a route
under /api/: unknown paths and methods, refused bodies.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request, Response
from fastapi.dependencies.models import Dependant
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute

from app.middleware.errors import (
    PROBLEM_MEDIA_TYPE,
    AppError,
    Problem,
    Unprocessable,
    problem_response,
)
from app.middleware.incident import log_incident


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ()))
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "the request is not valid"


def _query_names(dependant: Dependant) -> set[str]:
    names = {p.alias for p in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names


class ProblemRoute(APIRoute):
    """An APIRoute whose errors are problem+json responses."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        # Unknown query parameters are refused, not ignored: a misspelt filter (`sinse=`)
        # would otherwise silently return unfiltered data.
        known = _query_names(self.dependant)

        async def route_handler(request: Request) -> Response:
            unknown = sorted(set(request.query_params) - known)
            if unknown:
                names = ", ".join(repr(u) for u in unknown)
                allowed = ", ".join(sorted(known)) or "none"
                return problem_response(Unprocessable(
                    f"unknown query parameter(s) {names}; this endpoint takes: {allowed}"))
            repeated = sorted(k for k in known if len(request.query_params.getlist(k)) > 1)
            if repeated:
                return problem_response(Unprocessable(
                    f"query parameter(s) {', '.join(repeated)} given more than once; "
                    "give each at most once"))
            try:
                return await handler(request)
            except AppError as e:
                return problem_response(e)
            except RequestValidationError as e:
                return problem_response(Unprocessable(_validation_detail(e)))
            except Exception as e:
                # Machine clients get a problem body for this too, with a reference; the
                # traceback goes to the log under it, where the station's engineer finds it.
                reference = log_incident(request.method, request.url.path, e)
                return problem_response(AppError(
                    f"the station hit an unexpected error (reference {reference}); retry "
                    "later, and give the reference to the station's engineer if it persists"))

        return route_handler


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses=` entries documenting problem bodies for the given statuses."""
    descriptions = {
        304: "Not modified (the ETag in If-None-Match is current).",
        400: "Bad request, e.g. a malformed cursor.",
        401: "Missing, wrong or revoked API token.",
        404: "No such resource.",
        406: "The Accept header asks for a media type this resource does not have.",
        409: "The request conflicts with the stored data, e.g. a run without a solution.",
        422: "A parameter is not valid.",
        500: "Stored data of the run are damaged, or the station hit an unexpected error.",
        503: "This station cannot make the document now (e.g. PDF libraries missing).",
    }
    schema = Problem.model_json_schema()
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        if status == 304:
            out[status] = {"description": descriptions[status]}
            continue
        out[status] = {
            "description": descriptions[status],
            "content": {PROBLEM_MEDIA_TYPE: {"schema": schema}},
        }
    return out
