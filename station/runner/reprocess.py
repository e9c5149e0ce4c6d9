"""Re-process a stored run from its raw data, e.g. with a newer pipeline or other options.

The run's own stored profile gives the settings (averaging, iterations, ...) and the
limits the new result is judged against, by the same judge as the run's (station.verdict);
`max_iterations` / `tolerance` override the profile where the engineer asks. The stored
run is not changed: the caller shows the new result next to the original. Blocks for a
second or so: call it with `await asyncio.to_thread(reprocess_run, db, run_id)` from
async code.
"""

from __future__ import annotations

from dataclasses import dataclass

from station.config import ConfigError, Profile, profile_from_dict
from station.runner.context import processing_options
from station.srt.pipeline import ProcessingOptions, ProcessResult, process
from station.srt.solver import SolveError
from station.store.db import Database
from station.store.stored_run import (
    StoredRun,
    StoredRunDataError,
    StoredRunError,
    read_stored_run,
)
from station.verdict import VerdictTable, judge


class ReprocessError(ValueError):
    """The run cannot be processed again; the message says why."""


class NothingToReprocess(ReprocessError):
    """The run has no (complete) raw data stored: nothing to process."""


@dataclass(frozen=True)
class Reprocessed:
    stored: StoredRun
    profile: Profile
    options: ProcessingOptions
    result: ProcessResult
    verdicts: VerdictTable


def reprocess_run(db: Database, run_id: int, *, max_iterations: int | None = None,
                  tolerance: float | None = None) -> Reprocessed:
    """Solve the run again from its stored raw data and judge it (the run is not changed)."""
    try:
        stored = read_stored_run(db, run_id)
    except StoredRunDataError as e:
        raise ReprocessError(str(e)) from e
    except StoredRunError as e:
        raise NothingToReprocess(str(e)) from e
    try:
        profile = profile_from_dict(stored.profile, f"run {run_id}'s stored profile")
    except ConfigError as e:
        raise ReprocessError(f"run {run_id} cannot be re-processed: {e}") from e
    options = processing_options(profile, max_iterations=max_iterations, tolerance=tolerance)
    try:
        result = process(list(stored.sequences), stored.site, options)
    except (SolveError, ValueError) as e:
        raise ReprocessError(f"re-processing run {run_id} failed: {e}") from e
    return Reprocessed(stored, profile, options, result, judge(profile, result))
