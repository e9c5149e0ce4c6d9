"""Who is asking, and may they: session cookie, role checks, CSRF, the login rate limit.

Every page route depends on `require(role)`. It loads the session from the cookie through
the app's accounts (app/middleware/accounts.py: the station's or the fleet's users; no
session: `NotAuthenticated`, which the error handler turns into a redirect to /login),
checks the role, and for state-changing methods checks the CSRF token: the session's
token must come back as the `csrf_token` form field or as the `X-CSRF-Token` header
(htmx sends it from `hx-headers` on <body>).
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from typing import Annotated

from fastapi import Depends, Request

from app.middleware import peer
from app.middleware.errors import CsrfError, Forbidden, NotAuthenticated
from station.store import Database
from station.store.users import ROLES, User

SESSION_COOKIE = "srt_session"
LOGIN_CSRF_COOKIE = "srt_login_csrf"
CSRF_HEADER = "X-CSRF-Token"
CSRF_FIELD = "csrf_token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def database(request: Request) -> Database:
    return request.app.state.db


def client_address(request: Request) -> str:
    """The client's address for rate limits and the audit log (see app/middleware/peer.py)."""
    return peer.client_address(request, request.app.state.settings.trusted_proxies)


async def submitted_csrf(request: Request) -> str:
    token = request.headers.get(CSRF_HEADER, "")
    if token:
        return token
    content_type = request.headers.get("content-type", "")
    if content_type.startswith(("application/x-www-form-urlencoded", "multipart/form-data")):
        # Starlette caches the parsed form, so the route's Form(...) parameters still work.
        form = await request.form()
        value = form.get(CSRF_FIELD, "")
        return value if isinstance(value, str) else ""
    return ""


def same_token(a: str, b: str) -> bool:
    return bool(a) and bool(b) and hmac.compare_digest(a.encode(), b.encode())


def require(role: str) -> Callable[[Request], Awaitable[User]]:
    """A dependency: the logged-in user holding `role` (or a more powerful one)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")

    async def dependency(request: Request) -> User:
        token = request.cookies.get(SESSION_COOKIE, "")
        session = None
        if token:
            session = request.app.state.accounts.session_for(token)
        if session is None:
            raise NotAuthenticated("Please log in.")
        request.state.user = session.user
        request.state.csrf_token = session.csrf_token
        request.state.session_token = token
        if not session.user.may(role):
            raise Forbidden(
                f"This page is for the {role} role; you are logged in as "
                f"{session.user.name} ({session.user.role})."
            )
        if request.method not in SAFE_METHODS and not same_token(
            await submitted_csrf(request), session.csrf_token
        ):
            raise CsrfError(
                "The form's security token is missing or out of date; "
                "reload the page and try again."
            )
        return session.user

    return dependency


# Route parameters: `user: Engineer` admits engineers and admins, and so on.
Operator = Annotated[User, Depends(require("operator"))]
Engineer = Annotated[User, Depends(require("engineer"))]
Admin = Annotated[User, Depends(require("admin"))]
