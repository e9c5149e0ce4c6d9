"""Re-process a stored run from its raw data, e.g. with a newer pipeline or other options.

The stored run is not changed: the caller decides what to do with the new result (show
it next to the original, store a new coefficient set, ...). Blocks for a second or so:
call it with `await asyncio.to_thread(reprocess_run, db, run_id)` from async code.
"""

from __future__ import annotations

from station.srt.earth import Site
from station.srt.pipeline import ProcessingOptions, ProcessResult, SequenceData, process
from station.srt.sequences import sequence_from_spec
from station.store import raw as raw_store
from station.store import runs as runs_store
from station.store.db import Database


class ReprocessError(ValueError):
    """The run has no complete raw data to process."""


def run_sequence_data(db: Database, run_id: int, phase: str = "calibration"
                      ) -> tuple[Site, list[SequenceData]]:
    """The site and the raw data of each completed sequence of a run (last ok attempt)."""
    run = runs_store.get_run(db, run_id)
    if run is None:
        raise ReprocessError(f"there is no run {run_id}")
    s = run["site"]
    site = Site(s["latitude_deg"], s.get("height_m", 0.0), s.get("fixture_heading_deg", 0.0),
                s.get("gravity_mps2"))
    done = runs_store.completed_sequences(db, run_id, phase)
    if not done:
        raise ReprocessError(f"run {run_id} has no completed sequence")
    out = []
    for key, r in sorted(done.items(), key=lambda kv: kv[1]["position"]):
        spec = r["spec"]
        data = raw_store.read_sequence(db, run_id, phase, key, r["attempt"])
        if data.n == 0:
            raise ReprocessError(f"run {run_id} sequence {key}: no raw data stored")
        out.append(SequenceData(key, sequence_from_spec(spec), data.t, data.dtheta, data.dv,
                                (r["start_t0"], r["start_t1"]), (r["end_t0"], r["end_t1"]),
                                float(spec.get("rate_dps", 0.0))))
    return site, out


def reprocess_run(db: Database, run_id: int,
                  options: ProcessingOptions | None = None) -> ProcessResult:
    """Solve the run again from its stored raw data (the run itself is not changed)."""
    site, data = run_sequence_data(db, run_id)
    return process(data, site, options)
