"""Admin pages: users, product profiles and limits (versioned), API tokens, audit, outbox."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request
from fastapi.responses import RedirectResponse, Response

from app.middleware.auth import Admin, client_address, database
from app.middleware.errors import BadRequest, NotFound
from app.middleware.ids import INT64_MAX, PathId, QueryId
from station.config import DEFAULT_PROFILE, ConfigError, load_profile, profile_from_dict
from station.store import runs as store_runs
from station.store import tokens as store_tokens
from station.store import users as store_users

router = APIRouter(prefix="/admin", include_in_schema=False)


def _render(request: Request, name: str, ctx: dict[str, Any], status: int = 200) -> Response:
    return request.app.state.templates.render(request, name, ctx, status_code=status)


# -- users ----------------------------------------------------------------------------


def _users_page(request: Request, message: str = "", error: str = "", status: int = 200,
                secret: str = "") -> Response:
    with database(request).read() as conn:
        users = store_users.list_users(conn)
    return _render(request, "admin_users.html", {
        "users": users, "roles": store_users.ROLES, "message": message, "error": error,
        "secret": secret,
    }, status)


@router.get("/users")
def users(request: Request, user: Admin) -> Response:
    return _users_page(request)


@router.post("/users")
def create_user(
    request: Request, user: Admin,
    username: Annotated[str, Form()], role: Annotated[str, Form()],
    password: Annotated[str, Form()],
) -> Response:
    try:
        with database(request).write() as conn:
            new = store_users.create_user(conn, username, role, password)
            store_users.audit(conn, user.name, "user.create", f"user:{new.name}",
                              {"role": new.role}, ip=client_address(request))
    except store_users.UserError as e:
        return _users_page(request, error=f"User not created: {e}.", status=422)
    return _users_page(request, message=f"Created {new.role} {new.name}.")


def _target(conn: sqlite3.Connection, user_id: int) -> store_users.User:
    target = store_users.get_user(conn, user_id)
    if target is None:
        raise NotFound(f"There is no user {user_id}.")
    return target


def _would_lock_out(conn: sqlite3.Connection, target: store_users.User, *,
                    role: str | None = None,
                    disable: bool = False) -> bool:
    """Whether the change leaves the station without an enabled admin."""
    if target.role != "admin" or target.disabled:
        return False
    losing = disable or (role is not None and role != "admin")
    return losing and store_users.count_admins(conn) <= 1


@router.post("/users/{user_id}/role")
def set_role(request: Request, user: Admin, user_id: PathId,
             role: Annotated[str, Form()]) -> Response:
    try:
        with database(request).write() as conn:
            target = _target(conn, user_id)
            if _would_lock_out(conn, target, role=role):
                raise store_users.UserError("that would leave no enabled admin")
            store_users.set_role(conn, user_id, role)
            store_users.audit(conn, user.name, "user.role", f"user:{target.name}",
                              {"from": target.role, "to": role}, ip=client_address(request))
    except store_users.UserError as e:
        return _users_page(request, error=f"Role not changed: {e}.", status=422)
    return _users_page(request, message=f"{target.name} is now {role}.")


@router.post("/users/{user_id}/disabled")
def set_disabled(request: Request, user: Admin, user_id: PathId,
                 disabled: Annotated[bool, Form()]) -> Response:
    try:
        with database(request).write() as conn:
            target = _target(conn, user_id)
            if disabled and _would_lock_out(conn, target, disable=True):
                raise store_users.UserError("that would leave no enabled admin")
            store_users.set_disabled(conn, user_id, disabled)
            store_users.audit(conn, user.name, "user.disable" if disabled else "user.enable",
                              f"user:{target.name}", ip=client_address(request))
    except store_users.UserError as e:
        return _users_page(request, error=f"Not changed: {e}.", status=422)
    state = "disabled; their sessions are logged out" if disabled else "enabled"
    return _users_page(request, message=f"{target.name} is {state}.")


@router.post("/users/{user_id}/password")
def reset_password(request: Request, user: Admin, user_id: PathId,
                   password: Annotated[str, Form()]) -> Response:
    try:
        with database(request).write() as conn:
            target = _target(conn, user_id)
            store_users.set_password(conn, user_id, password)
            store_users.audit(conn, user.name, "user.password", f"user:{target.name}",
                              ip=client_address(request))
    except store_users.UserError as e:
        return _users_page(request, error=f"Password not changed: {e}.", status=422)
    return _users_page(request, message=f"Password of {target.name} reset; "
                                        "their sessions are logged out.")


# -- profiles and limits --------------------------------------------------------------


def profile_versions(conn: sqlite3.Connection) -> list[dict]:
    return [dict(r) for r in conn.execute(
        "SELECT id, profile_name, version, sha256, created_by, created_at, body"
        " FROM limits_versions ORDER BY profile_name, version DESC")]


def _file_profiles() -> list[Path]:
    return sorted(DEFAULT_PROFILE.parent.glob("*.toml"))


def _profiles_page(request: Request, *, edit_name: str = "", body_text: str = "",
                   message: str = "", error: str = "", status: int = 200) -> Response:
    with database(request).read() as conn:
        versions = profile_versions(conn)
    names = sorted({v["profile_name"] for v in versions})
    files = []
    for path in _file_profiles():
        try:
            p = load_profile(path)
            files.append({"path": path.name, "name": p.name, "version": p.version, "error": ""})
        except ConfigError as e:
            files.append({"path": path.name, "name": "?", "version": "?", "error": str(e)})
    if not body_text:
        latest = next((v for v in versions if v["profile_name"] == edit_name), None)
        if latest:
            body_text = json.dumps(json.loads(latest["body"]), indent=2)
        else:
            file = next((f for f in files if f["name"] == edit_name and not f["error"]), None)
            source = load_profile(DEFAULT_PROFILE.parent / file["path"]) if file else \
                load_profile(DEFAULT_PROFILE)
            body_text = json.dumps(source.as_dict(), indent=2)
            edit_name = edit_name or source.name
    station = request.app.state.station
    active = None
    if station is not None:
        newest = max((v["version"] for v in versions
                      if v["profile_name"] == station.profile.name), default=0)
        active = {"name": station.profile.name,
                  "version": max(newest, station.profile.version)}
    return _render(request, "admin_profiles.html", {
        "versions": versions, "names": names, "files": files, "edit_name": edit_name,
        "body_text": body_text, "message": message, "error": error, "active": active,
    }, status)


@router.get("/profiles")
def profiles(request: Request, user: Admin, name: str = "") -> Response:
    return _profiles_page(request, edit_name=name)


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not a number a profile can hold")


@router.post("/profiles")
def save_profile(request: Request, user: Admin, body: Annotated[str, Form()]) -> Response:
    """A new version of a profile: the body as JSON, validated; older versions stay.

    The next version number is the station's to give, and it is read, given and stored
    in one write transaction: two admins saving at once get consecutive versions.
    """
    try:
        data = json.loads(body, parse_constant=_no_constant)
        if not isinstance(data, dict) or not isinstance(data.get("profile"), dict):
            raise ValueError("the body must be a JSON object with a [profile] table")
        name = str(data["profile"].get("name", ""))
        file_version = int(data["profile"].get("version", 0) or 0)
        if not 0 <= file_version < INT64_MAX:
            raise ValueError(f"profile.version {file_version} is out of range")
        # Refuse a bad body before taking the write lock; the version is given below.
        data["profile"]["version"] = file_version + 1
        profile_from_dict(data, "the edited profile")
    except (ValueError, TypeError, OverflowError, ConfigError) as e:
        return _profiles_page(request, body_text=body, error=f"Not saved: {e}", status=422)
    try:
        with database(request).write() as conn:
            row = conn.execute("SELECT max(version) FROM limits_versions WHERE profile_name = ?",
                               (name,)).fetchone()
            data["profile"]["version"] = max(int(row[0] or 0), file_version) + 1
            profile = profile_from_dict(data, "the edited profile")
            store_runs.ensure_limits_version(conn, profile.name, profile.version,
                                             profile.as_dict(), profile.sha256(),
                                             created_by=user.name)
            store_users.audit(conn, user.name, "profile.change",
                              f"profile:{profile.name}", {"version": profile.version},
                              ip=client_address(request))
    except (ValueError, OverflowError, ConfigError, sqlite3.IntegrityError) as e:
        # Only a version number that cannot be stored (or a second station process
        # writing the same profile) gets here.
        return _profiles_page(request, body_text=body, status=409,
                              error=f"Not saved: {e}. Reload the page and save again.")
    return _profiles_page(request, edit_name=profile.name,
                          message=f"Saved {profile.name} version {profile.version}.")


@router.get("/profiles/{version_id}")
def profile_version(request: Request, user: Admin, version_id: PathId) -> Response:
    with database(request).read() as conn:
        row = conn.execute("SELECT * FROM limits_versions WHERE id = ?", (version_id,)).fetchone()
    if row is None:
        raise NotFound(f"There is no profile version {version_id}.")
    v = dict(row)
    v["pretty"] = json.dumps(json.loads(v["body"]), indent=2)
    return _render(request, "admin_profile_version.html", {"v": v})


# -- API tokens -----------------------------------------------------------------------


def _tokens_page(request: Request, *, secret: str = "", message: str = "", error: str = "",
                 status: int = 200) -> Response:
    tokens = store_tokens.list_tokens(database(request))
    return _render(request, "admin_tokens.html", {
        "tokens": tokens, "secret": secret, "message": message, "error": error,
    }, status)


@router.get("/tokens")
def tokens(request: Request, user: Admin) -> Response:
    return _tokens_page(request)


@router.post("/tokens")
def create_token(request: Request, user: Admin, name: Annotated[str, Form()]) -> Response:
    db = database(request)
    try:
        token, secret = store_tokens.create_token(db, name, created_by=user.name)
    except store_tokens.TokenError as e:
        return _tokens_page(request, error=f"Token not created: {e}.", status=422)
    with db.write() as conn:
        store_users.audit(conn, user.name, "token.create", f"token:{token.id}",
                          {"name": token.name}, ip=client_address(request))
    return _tokens_page(request, secret=secret,
                        message=f"Created token {token.name}. Copy it now: it is shown only once.")


@router.post("/tokens/{token_id}/revoke")
def revoke_token(request: Request, user: Admin, token_id: PathId) -> Response:
    db = database(request)
    try:
        token = store_tokens.revoke_token(db, token_id)
    except store_tokens.TokenError as e:
        raise NotFound(str(e)) from e
    with db.write() as conn:
        store_users.audit(conn, user.name, "token.revoke", f"token:{token.id}",
                          {"name": token.name}, ip=client_address(request))
    return _tokens_page(request, message=f"Revoked token {token.name}.")


# -- audit log and outbox -------------------------------------------------------------


@router.get("/audit")
def audit(request: Request, user: Admin, before: QueryId = None, username: str = "",
          action: str = "") -> Response:
    with database(request).read() as conn:
        entries = store_users.list_audit(conn, before_id=before, username=username or None,
                                         action_prefix=action or None)
    return _render(request, "admin_audit.html", {
        "entries": entries, "username": username, "action": action,
        "older": entries[-1].id if len(entries) == 200 else None,
    })


@router.get("/outbox")
def outbox(request: Request, user: Admin, status: str = "") -> Response:
    if status and status not in ("pending", "delivered", "failed"):
        raise BadRequest("status must be pending, delivered or failed")
    with database(request).read() as conn:
        counts = {r["status"]: r["n"] for r in conn.execute(
            "SELECT status, count(*) AS n FROM outbox GROUP BY status")}
        sql = ("SELECT id, run_id, idempotency_key, status, attempts, next_attempt_at,"
               " last_error, created_at, delivered_at FROM outbox")
        params: tuple = ()
        if status:
            sql += " WHERE status = ?"
            params = (status,)
        rows = [dict(r) for r in conn.execute(sql + " ORDER BY id DESC LIMIT 200", params)]
    return _render(request, "admin_outbox.html", {"rows": rows, "counts": counts,
                                                  "status": status})


@router.get("")
def admin_home(request: Request, user: Admin) -> Response:
    return RedirectResponse("/admin/users", 303)
