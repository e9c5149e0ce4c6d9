"""Fixtures several test files share: a fresh database, and one with the three users.

PostgreSQL (the fleet tests): one throwaway cluster per test session, started only when a
test asks for it (initdb + pg_ctl in a temporary folder, loopback, a free port; see
tests/pgcluster.py), a migrated template database, and a fresh copy of it per test.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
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


# -- the fleet: PostgreSQL ------------------------------------------------------------------

_db_numbers = itertools.count(1)


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator:
    from tests.pgcluster import PgCluster, PgUnavailable

    # mkdtemp in /tmp, not pytest's tmp_path: as root the server runs as `postgres`, which
    # cannot enter pytest's private (0700) folders.
    root = Path(tempfile.mkdtemp(prefix="srt-pg-"))
    try:
        cluster = PgCluster(root)
    except PgUnavailable as e:
        shutil.rmtree(root, ignore_errors=True)
        pytest.fail(str(e))
    cluster.start()
    try:
        yield cluster
    finally:
        cluster.stop()
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="session")
def fleet_template(pg_cluster) -> str:
    """A database with the fleet schema applied, copied for each test."""
    from fleet.db import open_fleet

    url = pg_cluster.create_database("fleet_template")
    open_fleet(url, max_size=1).close()
    return "fleet_template"


@pytest.fixture
def fleet_url(pg_cluster, fleet_template) -> Iterator[str]:
    """The URL of a fresh, migrated fleet database of this test's own."""
    name = f"fleet_test_{next(_db_numbers)}"
    url = pg_cluster.create_database(name, template=fleet_template)
    try:
        yield url
    finally:
        pg_cluster.drop_database(name)


@pytest.fixture(scope="session")
def twin_stations(tmp_path_factory) -> dict[str, Path]:
    """Two simulated stations' databases (line-1, line-2), each having calibrated the same
    unit once (tests/fleet_support.py); copy a file before changing it."""
    from tests.fleet_support import make_twin_stations

    return make_twin_stations(tmp_path_factory.mktemp("twin-stations"))
