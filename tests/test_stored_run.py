"""The one reader of a stored run (station.store.stored_run) on every path that reads one:
the page download, the API download, `db export`, re-processing (page and CLI) and the
runner's finishing; and re-processing with the run's own profile."""

from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import AppSettings
from station.config import load_profile, profile_with
from station.recording import load_recording, recording_from_bytes
from station.runner.reprocess import ReprocessError, reprocess_run
from station.sim.physics.scenario import ScenarioConfig
from station.srt.sequences import TABLE1_ORDER
from station.store import open_database
from station.store.stored_run import StoredRunError, read_stored_run
from station.store.tokens import create_token
from tests.stored_runs import store_simulated_run
from tests.users import csrf_of, login

pytestmark = pytest.mark.timeout(120)



@pytest.fixture(scope="module")
def stored(tmp_path_factory, users_template):
    """A stored run whose profile asks for 1 iteration and average of averages."""
    path = tmp_path_factory.mktemp("stored") / "station.db"
    shutil.copyfile(users_template, path)
    db = open_database(path)
    profile = profile_with(load_profile(), **{
        "profile.name": "one-pass", "windows.length_s": 2.0,
        "windows.averaging": "average_of_averages", "processing.iterations": 1})
    cfg = ScenarioConfig(grade="tactical", seed=2, sample_rate_hz=100.0, window_s=2.0,
                         settle_s=0.5, rate_dps=90.0, accel_dps2=360.0, serial="SN-READ")
    run_id = store_simulated_run(db, cfg, profile=profile)
    # The schedule's positions are not the profile's order (as after a reordering or a
    # resume): the reader must still give the run's own order.
    with db.write() as conn:
        conn.execute("UPDATE sequence_results SET position = 10 - position WHERE run_id = ?",
                     (run_id,))
    _, secret = create_token(db, "reader-test")
    yield {"db": db, "path": path, "run_id": run_id, "secret": secret}
    db.close()


def arrays(rec) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, tuple, tuple]]:
    return [(s.key, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s)
            for s in rec.sequences]


def same(a, b) -> bool:
    return len(a) == len(b) and all(
        x[0] == y[0] and x[4] == y[4] and x[5] == y[5]
        and all(np.array_equal(p, q) for p, q in zip(x[1:4], y[1:4], strict=True))
        for x, y in zip(a, b, strict=True))


def test_every_path_reads_the_same_data(stored, tmp_path: Path) -> None:
    db, run_id = stored["db"], stored["run_id"]
    reference = read_stored_run(db, run_id)
    assert reference.keys == [f"s{i}" for i in range(len(TABLE1_ORDER))]  # the run's order
    ref = arrays(reference.recording())
    n = db.query_one("SELECT sum(n) FROM raw_chunks WHERE run_id = ?", (run_id,))[0]
    assert sum(len(s.t) for s in reference.sequences) == n
    with TestClient(create_app(AppSettings(db_path=stored["path"]), db=db)) as c:
        assert login(c, "erik").status_code == 303
        page = c.get(f"/runs/{run_id}/recording.npz")
        api = c.get(f"/api/v1/runs/{run_id}/recording",
                    headers={"Authorization": f"Bearer {stored['secret']}"})
    assert same(arrays(recording_from_bytes(page.content)), ref)
    assert same(arrays(recording_from_bytes(api.content)), ref)
    out = tmp_path / "export.npz"
    p = subprocess.run([sys.executable, "-m", "station.cli", "db", "export", str(run_id),
                        "--out", str(out), "--db", str(stored["path"])],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    exported = load_recording(out)
    assert same(arrays(exported), ref) and exported.sample_rate_hz == 100.0
    assert exported.site == reference.site
    again = reprocess_run(db, run_id)
    assert same(arrays(again.stored.recording()), ref)


def test_reprocessing_uses_the_runs_own_profile_unless_overridden(stored) -> None:
    db, run_id = stored["db"], stored["run_id"]
    new = reprocess_run(db, run_id)
    assert new.options.max_iterations == 1 and new.result.iterations == 1
    assert new.options.measure.averaging == "average_of_averages"
    assert new.verdicts.parameters[0].max_abs == pytest.approx(5000e-6)  # the run's limits
    # The stored solution came from the same reader, settings and judge: same numbers.
    stored_set = db.query_one("SELECT errors, verdicts FROM coefficient_sets WHERE run_id = ?",
                              (run_id,))
    for name, value in json.loads(stored_set["errors"]).items():
        assert new.result.errors[name] == pytest.approx(value, rel=1e-9, abs=1e-15)
    assert json.loads(stored_set["verdicts"]) == new.verdicts.as_dict()
    more = reprocess_run(db, run_id, max_iterations=4, tolerance=0.5)
    assert (more.options.max_iterations, more.options.tolerance) == (4, 0.5)
    assert more.options.measure.averaging == "average_of_averages"


def test_reprocess_page_shows_the_profile_and_refuses_bad_overrides(stored) -> None:
    db, run_id = stored["db"], stored["run_id"]
    with TestClient(create_app(AppSettings(db_path=stored["path"]), db=db)) as c:
        assert login(c, "erik").status_code == 303
        csrf = csrf_of(c, f"/runs/{run_id}")
        r = c.post(f"/runs/{run_id}/reprocess",
                   data={"csrf_token": csrf, "iterations": "", "tolerance": ""})
        assert r.status_code == 200  # blank fields: the profile's settings
        assert "profile one-pass v1 (averaging average_of_averages), at most 1 iterations" in r.text
        r = c.post(f"/runs/{run_id}/reprocess", data={"csrf_token": csrf, "iterations": "3"})
        assert "at most 3 iterations" in r.text
        r = c.post(f"/runs/{run_id}/reprocess", data={"csrf_token": csrf, "iterations": "99"})
        assert r.status_code == 422 and "iterations" in r.text


def test_a_missing_sample_rate_is_one_clear_error_on_every_path(stored, tmp_path) -> None:
    path = tmp_path / "copy.db"
    with sqlite3.connect(stored["path"]) as src, sqlite3.connect(path) as dst:
        src.backup(dst)  # a consistent copy of a database in WAL mode
    db = open_database(path)
    run_id = stored["run_id"]
    with db.write() as conn:
        conn.execute("UPDATE runs SET sample_rate_hz = NULL WHERE id = ?", (run_id,))
    words = f"run {run_id} has no IMU sample rate stored"
    try:
        with pytest.raises(StoredRunError, match=words):
            read_stored_run(db, run_id)
        with pytest.raises(ReprocessError, match=words):
            reprocess_run(db, run_id)
        with TestClient(create_app(AppSettings(db_path=path), db=db)) as c:
            assert login(c, "erik").status_code == 303
            page = c.get(f"/runs/{run_id}/recording.npz")
            assert page.status_code == 404 and words in page.text
            api = c.get(f"/api/v1/runs/{run_id}/recording",
                        headers={"Authorization": f"Bearer {stored['secret']}"})
            assert api.status_code == 404 and words in api.json()["detail"]
    finally:
        db.close()
    p = subprocess.run([sys.executable, "-m", "station.cli", "db", "export", str(run_id),
                        "--out", str(tmp_path / "x.npz"), "--db", str(path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and words in p.stderr
