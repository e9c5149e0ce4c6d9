"""Logins behind one interface: the station's SQLite users and the fleet's PostgreSQL ones.

app/middleware/auth.py (sessions, roles, CSRF) and app/pages/login.py (the login form, its rate
limits) are written against `Accounts`, found as `request.app.state.accounts`, so the
station and the fleet server (fleet/users.py: `FleetAccounts`) log engineers in with
the same code. User management (app/pages/admin.py) stays the station's.
"""

from __future__ import annotations

from typing import Protocol

from station.store import Database
from station.store import users as store_users
from station.store.users import Session, User


class Accounts(Protocol):
    def session_for(self, token: str) -> Session | None:
        """The live session of a cookie token: not expired, user enabled; else None."""
        ...

    def authenticate(self, name: str, password: str) -> User | None:
        """The enabled user with this name and password (an unknown name costs a hash too)."""
        ...

    def login_failed(self, name: str | None, ip: str) -> None:
        """Audit a failed login."""
        ...

    def start_session(self, user: User, ttl_s: float, ip: str) -> str:
        """A new session of `user` (login recorded and audited); its cookie token."""
        ...

    def end_session(self, token: str, user: User, ip: str) -> None:
        """Log out: the session is gone, the logout audited."""
        ...


class StationAccounts:
    """The station's users, sessions and audit log (station.store.users)."""

    def __init__(self, db: Database) -> None:
        self.db = db

    def session_for(self, token: str) -> Session | None:
        with self.db.read() as conn:
            return store_users.session_for(conn, token)

    def authenticate(self, name: str, password: str) -> User | None:
        with self.db.read() as conn:
            return store_users.authenticate(conn, name, password)

    def login_failed(self, name: str | None, ip: str) -> None:
        with self.db.write() as conn:
            store_users.audit(conn, name, "login.failed", ip=ip)

    def start_session(self, user: User, ttl_s: float, ip: str) -> str:
        with self.db.write() as conn:
            token, _ = store_users.create_session(conn, user.id, ttl_s)
            store_users.record_login(conn, user.id)
            store_users.audit(conn, user.name, "login", f"user:{user.name}", ip=ip)
            store_users.purge_expired_sessions(conn)
        return token

    def end_session(self, token: str, user: User, ip: str) -> None:
        with self.db.write() as conn:
            store_users.delete_session(conn, token)
            store_users.audit(conn, user.name, "logout", f"user:{user.name}", ip=ip)
