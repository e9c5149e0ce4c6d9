"""The fleet's PostgreSQL store on a real cluster: migrations, ingest, reads, trends."""

from __future__ import annotations

import hashlib
import json
import shutil
import threading
from datetime import timedelta
from pathlib import Path

import numpy as np
import psycopg
import pytest

from fleet import ingest, migrate, storage
from fleet.db import FleetDbError, open_fleet
from station.recording import Recording, SequenceRecord, Site, recording_to_bytes
from station.srt.sequences import SEQUENCES
from tests.fleet_support import T0, record, record_bytes

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def fleet(fleet_url):
    db = open_fleet(fleet_url, max_size=4)
    try:
        yield db
    finally:
        db.close()


def push(db, station: str, rec: dict, recording: bytes | None = None) -> ingest.IngestResult:
    pushed = ingest.parse_push(record_bytes(rec), b'{"profile": {"name": "default"}}',
                               recording)
    with db.connection() as conn:
        return ingest.store_run(conn, station, pushed)


# -- migrations ---------------------------------------------------------------------------


def test_migrations_apply_once_and_refuse_edited_or_newer_schemas(pg_cluster, tmp_path):
    url = pg_cluster.create_database("fleet_migrations")
    try:
        with psycopg.connect(url, autocommit=True) as conn:
            versions = sorted(int(f.name[:4]) for f in
                              migrate.fleet_migrations_dir().glob("[0-9]*.sql"))
            assert versions[:2] == [1, 2]
            assert migrate.apply(conn) == versions
            assert migrate.apply(conn) == []
            st = migrate.status(conn)
            assert (st.current, st.pending, st.edited) == (versions[-1], [], [])
            # Edited after release: refused, naming the file.
            edited = tmp_path / "edited"
            shutil.copytree(migrate.fleet_migrations_dir(), edited)
            f = next(edited.glob("0001_*.sql"))
            f.write_text(f.read_text() + "\n-- an edit\n")
            with pytest.raises(migrate.MigrationError, match="0001 changed"):
                migrate.apply(conn, edited)
            # Written by newer software (a version no file has): refused.
            conn.execute("INSERT INTO schema_migrations (version, name, sha256) "
                         "VALUES (9999, 'future', 'x')")
            with pytest.raises(migrate.MigrationError, match="newer than this software"):
                migrate.apply(conn)
        with pytest.raises(FleetDbError, match="newer than this software"):
            open_fleet(url, max_size=1)
    finally:
        pg_cluster.drop_database("fleet_migrations")


def test_a_failing_migration_leaves_nothing_behind(pg_cluster, tmp_path):
    url = pg_cluster.create_database("fleet_bad_migration")
    try:
        bad = tmp_path / "bad"
        bad.mkdir()
        (bad / "0001_ok.sql").write_text("CREATE TABLE a (x int);\n")
        (bad / "0002_bad.sql").write_text("CREATE TABLE b (x int);\nSELECT no_such_fn();\n")
        with psycopg.connect(url, autocommit=True) as conn:
            with pytest.raises(migrate.MigrationError, match=r"0002_bad\.sql"):
                migrate.apply(conn, bad)
            assert migrate.status(conn, bad).applied == [1]
            assert conn.execute("SELECT to_regclass('b')").fetchone()[0] is None
            (bad / "0003_tx.sql").write_text("BEGIN;\nCREATE TABLE c (x int);\nCOMMIT;\n")
            with pytest.raises(migrate.MigrationError, match="contains BEGIN"):
                migrate.apply(conn, bad)
    finally:
        pg_cluster.drop_database("fleet_bad_migration")


def test_unreachable_database_says_so(pg_cluster):
    with pytest.raises(FleetDbError, match="cannot connect"):
        open_fleet(pg_cluster.url("no_such_database"), max_size=1)


# -- ingest -------------------------------------------------------------------------------


def test_a_repeated_push_stores_nothing_twice_and_a_changed_one_is_refused(fleet):
    rec = record(7, "SN-1", "line-1", T0)
    first = push(fleet, "line-1", rec)
    again = push(fleet, "line-1", rec)
    assert first.created and not again.created and again.run_id == first.run_id
    changed = {**rec, "operator": "mallory"}
    with pytest.raises(ingest.IngestConflict, match="already pushed its run 7"):
        push(fleet, "line-1", changed)
    # The same station run id from another station is another run.
    other = push(fleet, "line-2", {**rec, "station": "line-2"})
    assert other.created and other.run_id != first.run_id
    with fleet.connection() as conn:
        n_runs, n_params, n_trend = conn.execute(
            "SELECT (SELECT count(*) FROM runs), (SELECT count(*) FROM run_parameters), "
            "(SELECT sum(n) FROM trend_daily WHERE param = 'kxx')").fetchone()
        operator = storage.run_record(conn, first.run_id).record["operator"]
    assert (n_runs, n_params, n_trend, operator) == (2, 48, 2, "alice")


def test_a_record_differing_only_in_json_formatting_is_the_same_run(fleet):
    rec = record(8, "SN-8", "line-1", T0)
    first = push(fleet, "line-1", rec)
    pushed = ingest.parse_push(json.dumps(rec, indent=2, sort_keys=True).encode())
    with fleet.connection() as conn:
        again = ingest.store_run(conn, "line-1", pushed)
    assert not again.created and again.run_id == first.run_id


def test_a_station_cannot_push_another_stations_run(fleet):
    with pytest.raises(ingest.IngestForbidden, match="belongs to station 'line-1'"):
        push(fleet, "line-1", record(1, "SN-1", "line-2", T0))
    # A record naming no station is recorded under the token's name.
    result = push(fleet, "line-1", record(1, "SN-1", None, T0))
    with fleet.connection() as conn:
        assert storage.run_record(conn, result.run_id).summary.station == "line-1"


def test_the_same_run_pushed_twice_at_once_is_stored_once(fleet):
    rec = record(3, "SN-3", "line-1", T0)
    barrier = threading.Barrier(4)
    results: list[ingest.IngestResult] = []

    def go() -> None:
        barrier.wait()
        results.append(push(fleet, "line-1", rec))

    threads = [threading.Thread(target=go) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(r.created for r in results) == [False, False, False, True]
    assert len({r.run_id for r in results}) == 1


@pytest.mark.parametrize("change, message", [
    (lambda r: r.update(status="running"), "only ended runs"),
    (lambda r: r.update(outcome="MAYBE"), "'outcome' must be one of"),
    (lambda r: r.update(started_at="yesterday"), "'started_at' must be an ISO-8601"),
    (lambda r: r.pop("serial"), "'serial' must be a str"),
    (lambda r: r.update(id=True), "'id' must be a int"),
])
def test_an_invalid_record_is_refused_naming_the_field(change, message):
    rec = record(1, "SN-1", "line-1", T0)
    change(rec)
    with pytest.raises(ingest.IngestError, match=message):
        ingest.parse_push(record_bytes(rec))


def test_a_recording_is_checked_against_its_sha256_and_its_unit(tmp_path):
    t = np.arange(1, 401) / 100.0
    seq = SequenceRecord("s0", SEQUENCES["1"], 30.0, (0.0, 1.0), (3.0, 4.0), t,
                         np.zeros((400, 3)), np.zeros((400, 3)))
    data = recording_to_bytes(Recording(Site(45.0), 100.0, "SN-1", (seq,)))
    rec = record_bytes(record(1, "SN-1", "line-1", T0))
    with pytest.raises(ingest.IngestError, match="damaged on the way"):
        ingest.parse_push(rec, None, data, "0" * 64)
    with pytest.raises(ingest.IngestError, match="not a recording"):
        ingest.parse_push(rec, None, b"PK not a zip", None)
    other = record_bytes(record(1, "SN-2", "line-1", T0))
    with pytest.raises(ingest.IngestError, match="of unit 'SN-1', the record of 'SN-2'"):
        ingest.parse_push(other, None, data, None)
    ok = ingest.parse_push(rec, None, data, hashlib.sha256(data).hexdigest())
    assert ok.recording_sha256 == hashlib.sha256(data).hexdigest()


def test_a_recording_is_kept_compressed_and_served_as_pushed(fleet):
    rng = np.random.default_rng(1)
    t = np.arange(1, 2001) / 100.0
    seq = SequenceRecord("s0", SEQUENCES["1"], 30.0, (0.0, 1.0), (3.0, 4.0), t,
                         rng.standard_normal((2000, 3)).astype(np.float32).astype(float),
                         np.zeros((2000, 3)))
    data = recording_to_bytes(Recording(Site(45.0), 100.0, "SN-1", (seq,)))
    run = push(fleet, "line-1", record(1, "SN-1", "line-1", T0), data)
    older = push(fleet, "line-1", record(2, "SN-1", "line-1", T0 + timedelta(hours=1)), data)
    with fleet.connection() as conn:
        # A recording stored before migration 0003: the bytes as pushed.
        conn.execute("UPDATE recordings SET codec = 'identity', data = %s WHERE run_id = %s",
                     (data, older.run_id))
        codec, stored, size = conn.execute(
            "SELECT codec, octet_length(data), size FROM recordings WHERE run_id = %s",
            (run.run_id,)).fetchone()
        assert (codec, size) == ("zstd", len(data)) and stored < 0.97 * len(data)
        for rid in (run.run_id, older.run_id):
            got = storage.recording(conn, rid)
            assert got is not None and got.data == data
            assert got.sha256 == hashlib.sha256(data).hexdigest()


# -- reads --------------------------------------------------------------------------------


def _history(fleet) -> None:
    """SN-1 on line-1 (FAIL), then line-3 (PASS); SN-2 on line-1; in time order."""
    push(fleet, "line-1", record(1, "SN-1", "line-1", T0, outcome="FAIL"))
    push(fleet, "line-1", record(2, "SN-2", "line-1", T0 + timedelta(hours=1)))
    push(fleet, "line-3", record(1, "SN-1", "line-3", T0 + timedelta(hours=2)))


def test_unit_history_merges_every_stations_runs(fleet):
    _history(fleet)
    with fleet.connection() as conn:
        h = storage.unit_history(conn, "SN-1")
        assert storage.unit_history(conn, "SN-404") is None
    assert [(r.station, r.station_run_id, r.outcome) for r in h.runs] == [
        ("line-3", 1, "PASS"), ("line-1", 1, "FAIL")]
    assert h.stations == ["line-1", "line-3"]
    assert h.current_run_id == h.runs[0].id and h.current_coefficient_set["passed"] is True


def test_run_pages_are_keyset_and_filter_by_station_serial_and_outcome(fleet):
    _history(fleet)
    with fleet.connection() as conn:
        page1 = storage.list_runs(conn, storage.RunFilter(), direction="desc", after=None,
                                  limit=2)
        last = page1[-1]
        page2 = storage.list_runs(conn, storage.RunFilter(), direction="desc",
                                  after=(last.started_at, last.id), limit=2)
        by_station = storage.list_runs(conn, storage.RunFilter(station="line-1"),
                                       direction="desc", after=None, limit=10)
        failed = storage.list_runs(conn, storage.RunFilter(outcome="FAIL", serial="SN-1"),
                                   direction="asc", after=None, limit=10)
    assert [r.serial for r in page1 + page2] == ["SN-1", "SN-2", "SN-1"]
    assert [(r.station, r.serial) for r in by_station] == [("line-1", "SN-2"),
                                                            ("line-1", "SN-1")]
    assert [(r.station, r.outcome) for r in failed] == [("line-1", "FAIL")]


def test_a_trend_groups_one_parameter_by_station_and_week(fleet):
    # line-1: kxx 10e-6 and 20e-6 in week 1, 40e-6 in week 2; line-2: 5e-6 in week 1.
    for i, (st, days, v) in enumerate([("line-1", 0, 10e-6), ("line-1", 2, 20e-6),
                                       ("line-1", 8, 40e-6), ("line-2", 1, 5e-6)], start=1):
        push(fleet, st, record(i, f"SN-{i}", st, T0 + timedelta(days=days),
                               model="IMU-B" if st == "line-2" else "IMU-A",
                               values={"kxx": v}))
    with fleet.connection() as conn:
        tr = storage.trend(conn, "kxx", by="station", bucket="week")
        models = storage.trend(conn, "kxx", by="model", bucket="month")
        since = storage.trend(conn, "kxx", by="fleet", since=T0 + timedelta(days=7))
    line1 = next(s for s in tr.series if s.group == "line-1")
    assert [p.n for p in line1.points] == [2, 1]
    assert line1.points[0].start == T0.replace(hour=0)  # weeks start on Mondays
    assert line1.points[0].mean == pytest.approx(15e-6)
    assert line1.points[0].std == pytest.approx(7.0710678e-6)
    assert [(s.group, sum(p.n for p in s.points)) for s in models.series] == [
        ("IMU-A", 3), ("IMU-B", 1)]
    assert since.n_runs == 1 and since.series[0].points[0].max == pytest.approx(40e-6)


def test_storage_never_reads_runs_of_an_unknown_station(fleet):
    _history(fleet)
    with fleet.connection() as conn:
        assert storage.list_runs(conn, storage.RunFilter(station="nobody"), direction="desc",
                                 after=None, limit=10) == []
        assert storage.trend(conn, "kxx", station="nobody").series == []


def test_migration_files_of_the_fleet_are_not_station_migrations():
    from station.store.migrate import discover

    # migrations/fleet/ lives inside the station's folder; the station must not see it.
    assert all(m.path.parent.name == "migrations" for m in discover())
    assert Path(migrate.fleet_migrations_dir(), "0001_initial.sql").is_file()
