"""The three test users (one per role) and logging in as one of them."""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fastapi.testclient import TestClient

PASSWORDS = {"olga": "operator-pw", "erik": "engineer-pw", "ada": "admin-pw-1"}
ROLES = {"olga": "operator", "erik": "engineer", "ada": "admin"}


def login(c: TestClient, name: str, password: str | None = None, next_url: str = "/"):
    """Log `c` in through the login form (its CSRF cookie first); returns the response."""
    c.get("/login")
    return c.post("/login", data={
        "username": name, "password": password or PASSWORDS[name],
        "csrf_token": c.cookies.get("srt_login_csrf"), "next": next_url,
    }, follow_redirects=False)


def csrf_of(c: TestClient, path: str = "/") -> str:
    """The CSRF token of the forms on `path` (the session's)."""
    m = re.search(r'name="csrf_token" value="([^"]+)"', c.get(path).text)
    assert m, f"no form with a CSRF token on {path}"
    return m.group(1)
