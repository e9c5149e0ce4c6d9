"""The three test users (one per role) and logging in as one of them."""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fastapi.testclient import TestClient

    from station.store import Database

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


@contextmanager
def page_client(db_path: Path, db: Database, name: str | None) -> Iterator[TestClient]:
    """The whole web app on `db` in a TestClient, logged in as `name` (None: anonymous)."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import AppSettings

    with TestClient(create_app(AppSettings(db_path=db_path), db=db)) as c:
        if name is not None:
            assert login(c, name).status_code == 303
        yield c
