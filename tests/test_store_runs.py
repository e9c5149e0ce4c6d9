"""Run, sequence, raw-chunk and coefficient queries on a real SQLite file; a stored run
exported as a recording and re-processed gives the same answer as its raw data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from station.config import load_profile
from station.recording import load_recording, save_recording
from station.runner.context import processing_options
from station.runner.reprocess import reprocess_run
from station.sim.physics import ScenarioConfig, simulate_run
from station.srt.earth import Site
from station.srt.pipeline import SequenceData, process
from station.store import events as ev_store
from station.store import queries
from station.store import raw as raw_store
from station.store import runs as runs_store
from station.store.db import Database
from station.store.listing import RunFilter
from station.store.stored_run import stored_run


def new_run(db: Database, serial: str = "SN-1", **kw) -> int:
    p = load_profile()
    with db.write() as conn:
        return runs_store.create_run(conn, runs_store.NewRun(
            serial=serial, model="M", station_name="st", site=Site(45.0),
            operator="op", profile_name=p.name, profile_version=p.version,
            profile=p.as_dict(), profile_sha256=p.sha256(), sample_rate_hz=200.0,
            software_version="0.1.0", config_hash="h", **kw))


def test_run_life_cycle_and_listing(db: Database) -> None:
    a = new_run(db, "SN-A")
    b = new_run(db, "SN-B", sim_truth={"errors": {"kxx": 1e-6}})
    assert runs_store.get_run(db, b)["sim_truth"] == {"errors": {"kxx": 1e-6}}
    with db.write() as conn:
        assert runs_store.mark_running_as_interrupted(conn) == [a, b]
    assert [r["id"] for r in runs_store.interrupted_runs(db)] == [b, a]
    with db.write() as conn:
        runs_store.mark_resumed(conn, a, sequences_reused=3)
        runs_store.finish_run(conn, a, outcome="PASS", reasons=[], duration_s=12.5,
                              result={"errors": {}})
    run = runs_store.get_run(db, a)
    assert (run["status"], run["outcome"], run["resumed_count"], run["sequences_reused"]) == \
        ("finished", "PASS", 1, 3)
    assert run["serial"] == "SN-A" and run["station"] == "st" and run["ended_at"]
    # Keyset pagination, newest first.
    first = runs_store.list_runs(db, limit=1)
    assert [r["id"] for r in first] == [b]
    nxt = runs_store.list_runs(db, limit=5, before=(first[0]["started_at"], first[0]["id"]))
    assert [r["id"] for r in nxt] == [a]
    assert [r["id"] for r in runs_store.list_runs(db, RunFilter(serial="SN-A"))] == [a]
    assert [r["id"] for r in runs_store.list_runs(db, RunFilter(outcome="PASS"))] == [a]
    # A finished run must have an outcome: the schema refuses the contrary.
    with pytest.raises(Exception, match="CHECK"), db.write() as conn:
        conn.execute("UPDATE runs SET status = 'finished', outcome = NULL WHERE id = ?", (b,))


def test_changed_profile_under_same_version_is_refused(db: Database) -> None:
    new_run(db)
    p = load_profile()
    body = p.as_dict()
    body["windows"]["length_s"] = 99.0
    with pytest.raises(ValueError, match="increase \\[profile\\] version"), db.write() as conn:
        runs_store.ensure_limits_version(conn, p.name, p.version, body, "other-sha")


def test_sequences_attempts_and_coefficients(db: Database) -> None:
    rid = new_run(db)
    with db.write() as conn:
        s1 = runs_store.start_sequence(conn, rid, phase="calibration", seq_key="s0",
                                       seq_id="1", position=0, attempt=1, spec={"id": "1"})
        runs_store.end_sequence(conn, s1, status="failed", failure_reason="gap")
        s2 = runs_store.start_sequence(conn, rid, phase="calibration", seq_key="s0",
                                       seq_id="1", position=0, attempt=2, spec={"id": "1"})
        runs_store.end_sequence(conn, s2, status="ok", windows=(0.0, 1.0, 2.0, 3.0),
                                measurements={"dA_H_mps2": [0, 0, 0]}, quality={"n": 1})
        runs_store.start_sequence(conn, rid, phase="calibration", seq_key="s1", seq_id="2",
                                  position=1, attempt=1, spec={"id": "2"})
        runs_store.abandon_running_sequences(conn, rid, "interrupted")
    done = runs_store.completed_sequences(db, rid)
    assert list(done) == ["s0"] and done["s0"]["attempt"] == 2
    assert done["s0"]["measurements"] == {"dA_H_mps2": [0, 0, 0]}
    assert runs_store.attempts_so_far(db, rid, "calibration", "s0") == 2
    with db.read() as conn:
        assert queries.sequence_results(conn, rid)[-1]["failure_reason"] == "interrupted"
        unit = queries.unit_by_serial(conn, "SN-1")
    assert runs_store.current_coefficients(db, "SN-1") is None
    with db.write() as conn:
        cs = runs_store.add_coefficient_set(conn, unit_id=unit["id"], run_id=rid, kind="solved",
                                            values={"a": 1}, errors={"kxx": 1e-6},
                                            sigma={"kxx": 1e-7}, passed=False)
    assert runs_store.current_coefficients(db, "SN-1") is None  # failed and not approved
    with db.write() as conn:
        runs_store.approve_coefficient_set(conn, cs, "eng")
    cur = runs_store.current_coefficients(db, "SN-1")
    assert cur["values"] == {"a": 1} and cur["approved_by"] == "eng"
    with db.write() as conn:
        ev_store.add_event(conn, run_id=rid, kind="fault", message="m", level="error",
                           sample_index=7, data={"x": 1})
    ev = ev_store.run_events(db, rid)
    assert ev[0]["data"] == {"x": 1} and ev[0]["sample_index"] == 7


def test_raw_chunks_round_trip_in_sample_order(db: Database) -> None:
    rid = new_run(db)
    rng = np.random.default_rng(0)
    n = 450
    t = (np.arange(n) + 1) / 200.0
    dth, dv = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    counter, status = np.arange(n) % 128, np.full(n, 0x77)
    # Written out of order, in three chunks, as three transactions.
    for a, b in ((200, 450), (0, 100), (100, 200)):
        with db.write() as conn:
            raw_store.add_chunk(conn, run_id=rid, phase="calibration", seq_key="s0", attempt=1,
                                first_sample_index=a, t=t[a:b], dtheta=dth[a:b], dv=dv[a:b],
                                counter=counter[a:b], status=status[a:b],
                                missing=1 if a == 200 else 0)
    got = raw_store.read_sequence(db, rid, "calibration", "s0", 1)
    assert np.array_equal(got.index, np.arange(n)) and np.array_equal(got.t, t)
    assert np.array_equal(got.dtheta, dth) and np.array_equal(got.dv, dv)
    assert np.array_equal(got.counter, counter) and got.missing == 1
    assert raw_store.chunk_count(db, rid) == 3
    assert raw_store.read_sequence(db, rid, "calibration", "s9", 1).n == 0


def test_stored_run_exports_as_a_recording_and_reprocesses(db: Database,
                                                           tmp_path: Path) -> None:
    rec, _ = simulate_run(ScenarioConfig(seed=3, sample_rate_hz=200.0, window_s=5.0,
                                         settle_s=1.0))
    rid = new_run(db)
    with db.write() as conn:
        conn.execute("UPDATE runs SET site = ? WHERE id = ?",
                     ('{"latitude_deg": 45.0, "height_m": 100.0, "fixture_heading_deg": 30.0}',
                      rid))
    for pos, s in enumerate(rec.sequences):
        with db.write() as conn:
            sid = runs_store.start_sequence(conn, rid, phase="calibration", seq_key=s.key,
                                            seq_id=s.spec.id, position=pos, attempt=1,
                                            spec={**s.spec.as_dict(), "rate_dps": s.rate_dps})
        for a in range(0, len(s.t), 200):  # one-second chunks, each its own transaction
            b = min(a + 200, len(s.t))
            with db.write() as conn:
                raw_store.add_chunk(conn, run_id=rid, phase="calibration", seq_key=s.key,
                                    attempt=1, first_sample_index=1_000_000 * pos + a,
                                    t=s.t[a:b], dtheta=s.dtheta[a:b], dv=s.dv[a:b],
                                    counter=np.arange(a, b) % 128, status=np.zeros(b - a))
        with db.write() as conn:
            runs_store.end_sequence(conn, sid, status="ok",
                                    windows=(*s.start_window_s, *s.end_window_s))
    with db.read() as conn:
        exported = stored_run(conn, rid).recording()
    path = tmp_path / "run.npz"
    save_recording(path, exported)
    again = load_recording(path)
    for a, b in zip(rec.sequences, again.sequences, strict=True):
        assert a.key == b.key and np.array_equal(a.dtheta, b.dtheta)
        assert np.array_equal(a.t, b.t) and a.start_window_s == b.start_window_s
    # Re-processing uses the run's stored profile's settings: compare like with like.
    direct = process([SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s,
                                   s.end_window_s, s.rate_dps) for s in rec.sequences], rec.site,
                     processing_options(load_profile()))
    stored = reprocess_run(db, rid).result
    for n, v in direct.errors.items():
        assert stored.errors[n] == pytest.approx(v, rel=1e-9, abs=1e-15)
