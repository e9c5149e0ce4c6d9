"""The database foundation against real SQLite files: WAL, writer, readers, migrations."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from station.store import SchemaError, migrate, open_database, utcnow
from station.store.db import Database


def test_open_applies_migrations_and_sets_pragmas(tmp_path: Path) -> None:
    db = open_database(tmp_path / "s.db")
    latest = migrate.discover()[-1].version
    assert db.schema_version() == latest
    with db.read() as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    for t in ("stations", "units", "runs", "sequence_results", "raw_chunks", "events",
              "coefficient_sets", "limits_versions", "users", "sessions", "api_tokens",
              "audit_log", "outbox", "schema_migrations"):
        assert t in tables
    assert db.integrity_check() == "ok"
    db.close()
    # Reopening applies nothing.
    db2 = open_database(tmp_path / "s.db")
    assert db2.migrate() == []
    db2.close()


def test_write_commits_and_rolls_back(tmp_path: Path) -> None:
    db = open_database(tmp_path / "s.db")
    with db.write() as conn:
        conn.execute("INSERT INTO units (serial, model) VALUES ('SN-1', 'M')")
    with pytest.raises(RuntimeError), db.write() as conn:
        conn.execute("INSERT INTO units (serial, model) VALUES ('SN-2', 'M')")
        raise RuntimeError("boom")
    assert [r["serial"] for r in db.query("SELECT serial FROM units")] == ["SN-1"]
    # Foreign keys are enforced.
    with pytest.raises(sqlite3.IntegrityError):
        db.execute(
            "INSERT INTO runs (unit_id, operator, profile_name, software_version, config_hash)"
            " VALUES (999, 'op', 'p', '0', 'h')"
        )
    # Nested write joins the outer transaction.
    with db.write() as outer:
        outer.execute("INSERT INTO units (serial) VALUES ('SN-3')")
        with db.write() as inner:
            inner.execute("INSERT INTO units (serial) VALUES ('SN-4')")
    assert len(db.query("SELECT * FROM units")) == 3
    db.close()


def test_reader_sees_committed_state_while_writer_holds_lock(tmp_path: Path) -> None:
    db = open_database(tmp_path / "s.db")
    db.execute("INSERT INTO units (serial) VALUES ('A')")
    with db.write() as conn:
        conn.execute("INSERT INTO units (serial) VALUES ('B')")
        # WAL: a reader is not blocked and sees only committed rows.
        assert [r[0] for r in db.query("SELECT serial FROM units")] == ["A"]
    assert len(db.query("SELECT serial FROM units")) == 2
    db.close()


def test_concurrent_writers_from_threads_and_a_second_connection(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    db = open_database(path)
    other = Database(path)  # a second writer, as another process would have

    def work(d: Database, prefix: str) -> None:
        for i in range(50):
            d.execute("INSERT INTO units (serial) VALUES (?)", (f"{prefix}{i}",))

    threads = [threading.Thread(target=work, args=(d, p)) for d, p in
               ((db, "a"), (db, "b"), (other, "c"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert db.query_one("SELECT count(*) FROM units")[0] == 150
    other.close()
    db.close()


def test_timestamps_sort_with_sql_defaults(tmp_path: Path) -> None:
    db = open_database(tmp_path / "s.db")
    db.execute("INSERT INTO units (serial) VALUES ('A')")
    sql_ts = db.query_one("SELECT created_at FROM units")[0]
    py_ts = utcnow()
    assert len(sql_ts) == len(py_ts) == 24 and sql_ts.endswith("Z") and sql_ts <= py_ts
    db.close()


def _write(dirpath: Path, name: str, sql: str) -> None:
    (dirpath / name).write_text(sql, encoding="utf-8")


def test_migrations_in_order_with_gaps_each_atomic(tmp_path: Path) -> None:
    mig = tmp_path / "mig"
    mig.mkdir()
    _write(mig, "0001_a.sql", "CREATE TABLE a (x INTEGER);\n")
    _write(mig, "0003_b.sql", "CREATE TABLE b (x INTEGER);\nINSERT INTO a VALUES (1);\n")
    db = open_database(tmp_path / "s.db", migrations_dir=mig)
    assert db.schema_version() == 3
    # A failing migration leaves nothing behind: neither its table nor its bookkeeping.
    _write(mig, "0007_bad.sql", "CREATE TABLE c (x INTEGER);\nINSERT INTO nope VALUES (1);\n")
    with pytest.raises(SchemaError, match=r"0007_bad\.sql: no such table: nope"):
        db.migrate(mig)
    assert db.schema_version() == 3
    assert db.query_one("SELECT name FROM sqlite_master WHERE name = 'c'") is None
    (mig / "0007_bad.sql").unlink()
    # A trigger with BEGIN ... END is one statement.
    _write(mig, "0010_trig.sql",
           "CREATE TRIGGER t AFTER INSERT ON b BEGIN INSERT INTO a VALUES (NEW.x); END;\n")
    assert db.migrate(mig) == [10]
    db.execute("INSERT INTO b VALUES (5)")
    assert sorted(r[0] for r in db.query("SELECT x FROM a")) == [1, 5]
    db.close()


def test_refuses_newer_database_and_edited_migration(tmp_path: Path) -> None:
    mig = tmp_path / "mig"
    mig.mkdir()
    _write(mig, "0001_a.sql", "CREATE TABLE a (x INTEGER);\n")
    _write(mig, "0002_b.sql", "CREATE TABLE b (x INTEGER);\n")
    open_database(tmp_path / "s.db", migrations_dir=mig).close()
    (mig / "0002_b.sql").unlink()
    with pytest.raises(SchemaError, match="newer than this software"):
        open_database(tmp_path / "s.db", migrations_dir=mig)
    _write(mig, "0002_b.sql", "CREATE TABLE b (x INTEGER, y INTEGER);\n")
    with pytest.raises(SchemaError, match=r"0002.*changed after they were applied"):
        open_database(tmp_path / "s.db", migrations_dir=mig)


def test_check_only_open_names_the_upgrade_command(tmp_path: Path) -> None:
    mig = tmp_path / "mig"
    mig.mkdir()
    _write(mig, "0001_a.sql", "CREATE TABLE a (x INTEGER);\n")
    open_database(tmp_path / "s.db", migrations_dir=mig).close()
    _write(mig, "0002_b.sql", "CREATE TABLE b (x INTEGER);\n")
    with pytest.raises(SchemaError, match="srt-station db upgrade"):
        open_database(tmp_path / "s.db", upgrade=False, migrations_dir=mig)


def test_missing_directory_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SchemaError, match="does not exist"):
        open_database(tmp_path / "nope" / "s.db")
