"""Login, sessions, roles, CSRF, rate limiting and the audit log, against a real SQLite file.

The app runs in-process (Starlette's TestClient drives the real ASGI app); the browser
tests in test_web_browser.py repeat the main paths through uvicorn and Chromium.
"""

from __future__ import annotations

import re
import time

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import AppSettings
from station.store import users as store_users
from tests.users import PASSWORDS, csrf_of, login


@pytest.fixture
def db(users_db):
    """The three users' database (tests/conftest.py), copied for each test."""
    return users_db


def make_client(tmp_path, db, **settings) -> TestClient:
    app = create_app(AppSettings(db_path=tmp_path / "station.db", **settings), db=db)
    return TestClient(app)


@pytest.fixture
def client(tmp_path, db):
    with make_client(tmp_path, db) as c:
        yield c


def test_pages_without_session_redirect_to_login(client):
    for path in ("/", "/units", "/runs/1", "/trends", "/admin/users", "/admin/audit"):
        r = client.get(path, follow_redirects=False)
        assert r.status_code == 303, path
        assert r.headers["location"].startswith("/login?next=")


def test_htmx_request_without_session_gets_hx_redirect(client):
    r = client.get("/units", headers={"HX-Request": "true"}, follow_redirects=False)
    assert r.status_code == 401
    assert r.headers["HX-Redirect"].startswith("/login")


def test_login_sets_httponly_samesite_expiring_cookie(client):
    r = login(client, "olga")
    assert r.status_code == 303 and r.headers["location"] == "/"
    cookie = next(v for k, v in r.headers.multi_items()
                  if k == "set-cookie" and v.startswith("srt_session="))
    assert "HttpOnly" in cookie
    assert "SameSite=lax" in cookie
    assert "Max-Age=28800" in cookie
    assert client.get("/").status_code == 200


def test_session_token_is_stored_only_as_hash(client, db):
    login(client, "olga")
    token = client.cookies.get("srt_session")
    rows = db.query("SELECT token_hash FROM sessions")
    assert len(rows) == 1
    assert token not in rows[0]["token_hash"]


def test_wrong_password_is_refused_and_audited(client, db):
    r = login(client, "olga", "not-it")
    assert r.status_code == 401
    assert "Wrong user name or password" in r.text
    assert client.get("/", follow_redirects=False).status_code == 303
    with db.read() as conn:
        actions = [e.action for e in store_users.list_audit(conn)]
    assert "login.failed" in actions


def test_login_without_login_csrf_is_refused(client):
    client.get("/login")
    r = client.post("/login", data={"username": "olga", "password": PASSWORDS["olga"]})
    assert r.status_code == 403
    assert "expired" in r.text


def test_open_redirect_after_login_is_not_followed(client):
    client.get("/login")
    r = client.post("/login", data={
        "username": "olga", "password": PASSWORDS["olga"],
        "csrf_token": client.cookies.get("srt_login_csrf"), "next": "//evil.example/x",
    }, follow_redirects=False)
    assert r.headers["location"] == "/"


def test_login_rate_limited_after_repeated_failures(tmp_path, db):
    with make_client(tmp_path, db, login_max_failures=3, login_window_s=60.0) as c:
        for _ in range(3):
            assert login(c, "olga", "wrong").status_code == 401
        r = login(c, "olga")  # even the right password waits
        assert r.status_code == 429
        assert int(r.headers["Retry-After"]) > 0
        assert "Too many failed logins" in r.text
        # Someone else at the same station can still log in.
        assert login(c, "erik").status_code == 303


def test_login_rate_limited_per_address_across_names(tmp_path, db):
    with make_client(tmp_path, db, login_max_failures_per_address=4) as c:
        for name in ("a1", "a2", "a3", "a4"):
            assert login(c, name, "wrong").status_code == 401
        assert login(c, "erik").status_code == 429


def test_session_expires(tmp_path, db):
    with make_client(tmp_path, db, session_ttl_s=1.0) as c:
        login(c, "olga")
        token = c.cookies.get("srt_session")
        assert c.get("/", follow_redirects=False).status_code == 200
        time.sleep(1.2)
        c.cookies.set("srt_session", token)  # the server must refuse it, not only the browser
        assert c.get("/", follow_redirects=False).status_code == 303


def test_operator_cannot_reach_engineer_or_admin_pages(client):
    login(client, "olga")
    for path in ("/units", "/runs/1", "/trends", "/admin/users", "/admin/tokens",
                 "/admin/profiles", "/admin/audit", "/admin/outbox"):
        r = client.get(path, follow_redirects=False)
        assert r.status_code == 403, path
        assert "for the" in r.text


def test_engineer_cannot_reach_admin_pages(client):
    login(client, "erik")
    assert client.get("/units").status_code == 200
    assert client.get("/admin/users").status_code == 403


def test_post_without_csrf_token_is_refused(client, db):
    login(client, "ada")
    r = client.post("/admin/users", data={"username": "eve", "role": "admin",
                                          "password": "password-x"})
    assert r.status_code == 403
    with db.read() as conn:
        assert store_users.get_user_by_name(conn, "eve") is None
    r = client.post("/admin/users", data={"username": "eve", "role": "admin",
                                          "password": "password-x", "csrf_token": "forged"})
    assert r.status_code == 403


def test_post_with_csrf_header_or_field_is_accepted(client, db):
    login(client, "ada")
    csrf = csrf_of(client)
    r = client.post("/admin/users", data={"username": "eve", "role": "engineer",
                                          "password": "password-x", "csrf_token": csrf})
    assert r.status_code == 200 and "Created engineer eve" in r.text
    r = client.post("/admin/users", data={"username": "fay", "role": "operator",
                                          "password": "password-y"},
                    headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200
    with db.read() as conn:
        assert store_users.get_user_by_name(conn, "fay").role == "operator"


def test_admin_user_changes_are_audited_and_end_sessions(tmp_path, db):
    with make_client(tmp_path, db) as admin, make_client(tmp_path, db) as olga:
        login(admin, "ada")
        login(olga, "olga")
        assert olga.get("/", follow_redirects=False).status_code == 200
        csrf = csrf_of(admin)
        with db.read() as conn:
            olga_id = store_users.get_user_by_name(conn, "olga").id
        r = admin.post(f"/admin/users/{olga_id}/disabled",
                       data={"disabled": "true", "csrf_token": csrf})
        assert r.status_code == 200
        assert olga.get("/", follow_redirects=False).status_code == 303
        assert login(olga, "olga").status_code == 401  # disabled accounts cannot log in
        admin.post(f"/admin/users/{olga_id}/disabled", data={"disabled": "false",
                                                              "csrf_token": csrf})
        admin.post(f"/admin/users/{olga_id}/password", data={"password": "new-password",
                                                              "csrf_token": csrf})
        assert login(olga, "olga", "new-password").status_code == 303
        r = admin.get("/admin/audit")
        for action in ("user.disable", "user.enable", "user.password", "login"):
            assert f"<td>{action}</td>" in r.text, action


def test_last_admin_cannot_be_demoted(client, db):
    login(client, "ada")
    csrf = csrf_of(client)
    with db.read() as conn:
        ada = store_users.get_user_by_name(conn, "ada")
    r = client.post(f"/admin/users/{ada.id}/role", data={"role": "operator", "csrf_token": csrf})
    assert r.status_code == 422 and "no enabled admin" in r.text


def test_logout_ends_session(client, db):
    login(client, "olga")
    csrf = csrf_of(client)
    assert client.post("/logout", data={"csrf_token": csrf},
                       follow_redirects=False).status_code == 303
    assert client.get("/", follow_redirects=False).status_code == 303
    assert db.query_one("SELECT count(*) FROM sessions")[0] == 0


def test_passwords_are_argon2_hashes(db):
    rows = db.query("SELECT password_hash FROM users")
    assert all(r["password_hash"].startswith("$argon2id$") for r in rows)


def test_api_tokens_page_creates_and_revokes(client, db):
    login(client, "ada")
    csrf = csrf_of(client)
    r = client.post("/admin/tokens", data={"name": "mes-line-3", "csrf_token": csrf})
    secret = re.search(r'id="token-secret">([^<]+)<', r.text).group(1)
    api = client.get("/api/v1/runs", headers={"Authorization": f"Bearer {secret}"})
    assert api.status_code == 200
    token_id = db.query_one("SELECT id FROM api_tokens WHERE name = 'mes-line-3'")["id"]
    client.post(f"/admin/tokens/{token_id}/revoke", data={"csrf_token": csrf})
    api = client.get("/api/v1/runs", headers={"Authorization": f"Bearer {secret}"})
    assert api.status_code == 401
    audit = client.get("/admin/audit").text
    assert "token.create" in audit and "token.revoke" in audit


def test_pages_carry_security_headers(client):
    r = client.get("/login")
    assert r.headers["x-frame-options"] == "DENY"
    assert r.headers["x-content-type-options"] == "nosniff"
    assert "script-src 'self'" in r.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
