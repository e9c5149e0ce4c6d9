"""Fixtures several test files share: a fresh database, and one with the three users."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from station.store import open_database
from station.store import users as store_users
from station.store.db import Database
from tests.users import PASSWORDS, ROLES


@pytest.fixture
def db(tmp_path: Path) -> Iterator[Database]:
    """A new station database (schema up to date) in the test's own folder."""
    database = open_database(tmp_path / "station.db")
    yield database
    database.close()


@pytest.fixture(scope="session")
def users_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database file holding the three users (tests/users.py), made once: argon2 takes a
    quarter of a second per password, so tests copy this file instead of hashing again."""
    path = tmp_path_factory.mktemp("users") / "station.db"
    with open_database(path) as database, database.write() as conn:
        for name, pw in PASSWORDS.items():
            store_users.create_user(conn, name, ROLES[name], pw)
    return path


@pytest.fixture
def users_db(tmp_path: Path, users_template: Path) -> Iterator[Database]:
    """A copy of `users_template` as the test's database (tmp_path / "station.db")."""
    target = tmp_path / "station.db"
    shutil.copyfile(users_template, target)
    database = open_database(target)
    yield database
    database.close()
