"""Fixtures several test files share: a fresh database, one with the three users, and one
with a real calibration by the runner.

PostgreSQL (the fleet tests): one throwaway cluster per test session, started only when a
test asks for it (initdb + pg_ctl in a temporary folder, loopback, a free port; see
tests/pgcluster.py), a migrated template database, and a fresh copy of it per test.

Markers (pyproject.toml), set here from what a test uses so that they stay consistent:
`browser` (the `browser` fixture: headless Chromium), `pg` (the suite's PostgreSQL
cluster), `calibration` (a real calibration by the runner on the simulators, in the test
or in a fixture it uses). `make test-fast` leaves those and `slow` out.

Under pytest-xdist (`make test`: two workers, `--dist loadgroup`) every test that runs a
simulated station against the wall clock (the runner, a simulated IMU streaming at kHz
rates, the simulated fixture's timing) is in the group `simulation`, and every browser
test (a live station in Chromium) in `simulation-browser`: within a group they run one
after another, and the two groups take a worker each, beside the computations that no
clock hurries. Two simulations side by side are slower, not different: the simulated
clock waits for the station that reads it (docs/architecture.md section 4). The session
fixtures built by simulation (`calibrated_station`, `twin_stations`) are used by the
`simulation` group only, so they are made once.
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from station.store import open_database
from station.store import users as store_users
from station.store.db import Database
from tests.users import PASSWORDS, ROLES

#: Modules each of whose tests runs a full calibration by the runner on the simulators (in
#: the test or a subprocess `calibrate --sim`): marked `calibration`. A module with only
#: some such tests marks those itself (`@pytest.mark.calibration`).
CALIBRATION_MODULES = frozenset({
    "test_calibrate_sim", "test_fit_consistency", "test_fixture_acceptance",
    "test_runner_db_stall", "test_runner_verification",
})
#: Further modules whose tests pace a simulator on the wall clock (the runner with short
#: profiles, a simulated IMU streaming at kHz rates, the simulated fixture's servo and
#: timeouts, the CLI against them): in the `simulation` xdist group with the calibrations
#: and the browser tests. (Beside the group, on a machine loaded many times over, the
#: fixture's ringing-servo test missed the ring it waits for.)
SIMULATION_MODULES = CALIBRATION_MODULES | {
    "test_runner_faults", "test_runner_fixture_link", "test_runner_multislot",
    "test_imu_link", "test_imu_stream", "test_imu_cli", "test_stim300_datasheet",
    "test_fixture_check", "test_fixture_cli", "test_fixture_link", "test_fixture_resilience",
    "test_fixture_rtu_physics", "test_web_cli", "test_sim_pacing", "test_runner_motion_seen",
    "test_disk_full", "test_store_backup",
}
#: Session fixtures that are real calibrations: a test using one is a `calibration` test.
CALIBRATION_FIXTURES = frozenset({"calibrated_station", "twin_stations"})


@pytest.hookimpl(tryfirst=True)  # before `-m` deselects by these markers
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if "browser" in names:
            item.add_marker(pytest.mark.browser)
        if "pg_cluster" in names:
            item.add_marker(pytest.mark.pg)
        if names & CALIBRATION_FIXTURES or module in CALIBRATION_MODULES:
            item.add_marker(pytest.mark.calibration)
        # Two groups, one per worker: the browser's and the rest. Since the simulated clock
        # waits for the station (issue 19), two simulations side by side are slower, not
        # different; within a group they still run one after another.
        if item.get_closest_marker("browser"):
            item.add_marker(pytest.mark.xdist_group("simulation-browser"))
        elif item.get_closest_marker("calibration") or module in SIMULATION_MODULES:
            item.add_marker(pytest.mark.xdist_group("simulation"))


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


@pytest.fixture(scope="session")
def calibrated_station(tmp_path_factory, users_template: Path) -> CalibratedStation:
    """A station database with the three users and one real calibration by the runner on
    the simulated fixture and IMU (tests/test_api_support.py `calibrate_sim_run`), made
    once per session; `copy()` it into a test's or module's own folder before using it."""
    from tests.test_api_support import CALIBRATED_SERIAL, calibrate_sim_run

    path = tmp_path_factory.mktemp("calibrated") / "station.db"
    shutil.copyfile(users_template, path)
    with open_database(path) as database:
        run_id = calibrate_sim_run(database, CALIBRATED_SERIAL)
    return CalibratedStation(path, run_id)


@dataclass(frozen=True)
class CalibratedStation:
    path: Path
    run_id: int

    def copy(self, folder: Path) -> Path:
        target = folder / "station.db"
        shutil.copyfile(self.path, target)
        return target
