"""/login and /logout.

The login form is protected against login CSRF with a double-submit token: a random value
in a cookie that the form must echo, since there is no session yet to hold one.
"""

from __future__ import annotations

import secrets

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response

from app.middleware.auth import (
    LOGIN_CSRF_COOKIE,
    SESSION_COOKIE,
    Operator,
    client_address,
    same_token,
)
from app.middleware.errors import CsrfError, RateLimited
from app.middleware.ratelimit import GateBusy, TooManyFailures
from station.store.users import User

router = APIRouter(include_in_schema=False)


def safe_next(target: str) -> str:
    """Only local paths: an attacker's link must not send a fresh login elsewhere."""
    if target.startswith("/") and not target.startswith("//") and "\\" not in target:
        return target
    return "/"


def _login_page(
    request: Request, *, next_: str, username: str = "", error: str = "", status: int = 200
) -> Response:
    token = request.cookies.get(LOGIN_CSRF_COOKIE) or secrets.token_urlsafe(32)
    response = request.app.state.templates.render(
        request,
        "login.html",
        {"login_csrf": token, "next": next_, "username": username, "error": error},
        status_code=status,
    )
    response.set_cookie(
        LOGIN_CSRF_COOKIE, token, httponly=True, samesite="strict",
        secure=request.app.state.settings.cookie_secure, path="/login",
    )
    return response


@router.get("/login")
def login_form(request: Request, next: str = "/") -> Response:
    return _login_page(request, next_=safe_next(next))


@router.post("/login")
async def login(
    request: Request,
    username: str = Form(""),
    password: str = Form(""),
    csrf_token: str = Form(""),
    next: str = Form("/"),
) -> Response:
    settings = request.app.state.settings
    if not same_token(csrf_token, request.cookies.get(LOGIN_CSRF_COOKIE, "")):
        raise CsrfError("The login form expired; reload the page and log in again.")
    name = username.strip()
    address = client_address(request)
    # The slot is taken before the password is checked: concurrent guesses cannot all
    # be checked before the first failure is counted.
    try:
        # User names have at most 64 characters: a longer one is counted under its first
        # 64, so that a guesser cannot fill the limiter's memory with huge keys.
        attempt = request.app.state.login_limiter.begin(user=name[:64], ip=address)
    except TooManyFailures as e:
        raise RateLimited(
            f"Too many failed logins; wait {e.retry_after_s:.0f} s before trying again.",
            e.retry_after_s,
        ) from e
    accounts = request.app.state.accounts

    def check() -> User | None:
        return accounts.authenticate(name, password)

    try:
        user = await request.app.state.password_gate.run(check)
    except GateBusy:
        attempt.succeeded(forgive=())  # not checked: the slot is given back
        raise RateLimited("The station is checking other logins; try again in a moment.",
                          1.0) from None
    except BaseException:
        attempt.failed()
        raise
    if user is None:
        attempt.failed()
        accounts.login_failed(name or None, address)
        return _login_page(
            request, next_=safe_next(next), username=username,
            error="Wrong user name or password (or the account is disabled).", status=401,
        )
    attempt.succeeded()
    token = accounts.start_session(user, settings.session_ttl_s, address)
    response = RedirectResponse(safe_next(next), 303)
    response.set_cookie(
        SESSION_COOKIE, token, max_age=max(1, round(settings.session_ttl_s)), httponly=True,
        samesite="lax", secure=settings.cookie_secure, path="/",
    )
    response.delete_cookie(LOGIN_CSRF_COOKIE, path="/login")
    return response


@router.post("/logout")
def logout(request: Request, user: Operator) -> Response:
    request.app.state.accounts.end_session(request.state.session_token, user,
                                           client_address(request))
    response = RedirectResponse("/login", 303)
    response.delete_cookie(SESSION_COOKIE, path="/")
    return response
