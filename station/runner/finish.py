"""The end of a run: process the stored raw data, judge, and store the result at once.

    result = await finish.solve()                    # the one reader, then the pipeline
    table = judge(profile, result)                   # station.verdict, the only judge
    outcome = await finish.store_result(result, table)

The processing reads the run's raw data back through the store's one reader
(station.store.stored_run), exactly as re-processing and the downloads do. The solved
coefficient set with its verdict table, the run's outcome and reasons, its noise figures
and the outbox row for the MES are written in one transaction, so a finished run always
has them all.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from station.mes.records import run_record
from station.runner.context import RunContext
from station.runner.faults import RunFailed
from station.runner.jsonable import jsonable
from station.runner.storage import RunStore
from station.srt.compensation import CoefficientSet
from station.srt.pipeline import ProcessResult, process
from station.srt.solver import SolveError
from station.states import Outcome, Phase
from station.store import outbox as outbox_store
from station.store import runs as runs_store
from station.store.stored_run import StoredRunError, read_stored_run
from station.verdict import Verdict, VerdictTable


@dataclass(frozen=True)
class RunOutcome:
    run_id: int
    serial: str
    outcome: Outcome
    reasons: list[str]
    result: dict[str, Any] | None
    duration_s: float
    resumed: bool
    sequences_reused: int
    verdicts: VerdictTable | None = None


class Finisher:
    def __init__(self, ctx: RunContext, store: RunStore,
                 duration_s: Callable[[], float]) -> None:
        self.ctx = ctx
        self.store = store
        self.duration_s = duration_s
        #: The processing result as stored in runs.result (JSON-able), once solved.
        self.result: dict[str, Any] | None = None

    async def solve(self, phase: Phase = Phase.CALIBRATION,
                    coefficients: CoefficientSet | None = None) -> ProcessResult:
        """Process the stored raw data of `phase` (every profile sequence must be there)."""
        ctx = self.ctx
        try:
            stored = await asyncio.to_thread(read_stored_run, self.store.db, ctx.run_id, phase)
        except StoredRunError as e:
            raise RunFailed(f"the stored raw data cannot be read: {e}") from e
        have = set(stored.keys)
        for k, s in zip(ctx.profile.sequence_keys(), ctx.profile.sequences, strict=True):
            if k not in have:
                raise RunFailed(f"sequence {s.id} ({k}) has no complete measurement")
        try:
            return await asyncio.to_thread(process, list(stored.sequences), stored.site,
                                           ctx.options, coefficients)
        except SolveError as e:
            raise RunFailed(f"the measurements cannot be solved: {e}") from e

    def keep(self, result: ProcessResult) -> None:
        self.result = jsonable(result.as_dict())

    async def store_verification(self, ver: ProcessResult, left: dict[str, float],
                                 table: VerdictTable) -> None:
        """The verification pass's set: the errors left, passed if its checks all pass."""
        checks = [c for c in table.checks if c.name.startswith("verification.")]
        reasons = [c.reason for c in checks if c.verdict == Verdict.FAIL]
        assert self.result is not None
        self.result["verification"] = {"errors_left": left, "reasons": reasons,
                                       "errors": ver.errors}
        ctx = self.ctx

        def write(conn: Any) -> None:
            unit_id = runs_store.unit_id(conn, ctx.serial)
            runs_store.add_coefficient_set(
                conn, unit_id=unit_id, run_id=ctx.run_id, kind="verification",
                values=jsonable(ver.coefficients.as_dict()), errors=left,
                sigma=jsonable(ver.sigma), passed=not reasons)

        await self.store.write(write)

    async def store_result(self, result: ProcessResult, table: VerdictTable) -> Outcome:
        """Coefficient set + verdict table, outcome + reasons and the outbox row, at once."""
        outcome = Outcome.PASS if table.passed else Outcome.FAIL
        ctx, stored_result, duration = self.ctx, self.result, self.duration_s()

        def write(conn: Any) -> None:
            unit_id = runs_store.unit_id(conn, ctx.serial)
            runs_store.add_coefficient_set(
                conn, unit_id=unit_id, run_id=ctx.run_id, kind="solved",
                values=jsonable(result.coefficients.as_dict()), errors=result.errors,
                sigma=jsonable(result.sigma), verdicts=table)
            runs_store.finish_run(conn, ctx.run_id, outcome=outcome, reasons=table.reasons,
                                  duration_s=duration, result=stored_result)
            runs_store.add_noise_figures(conn, ctx.run_id, unit_id,
                                         (stored_result or {}).get("noise"))
            _outbox(conn, ctx.run_id)

        await self.store.write(write)
        return outcome

    async def store_failure(self, reason: str) -> None:
        """A run that could not produce a result: FAIL with the reason, sent to the MES."""
        ctx, stored_result, duration = self.ctx, self.result, self.duration_s()

        def write(conn: Any) -> None:
            runs_store.finish_run(conn, ctx.run_id, outcome=Outcome.FAIL, reasons=[reason],
                                  duration_s=duration, result=stored_result)
            _outbox(conn, ctx.run_id)

        await self.store.write(write)

    async def store_abort(self, by: str, reason: str) -> None:
        ctx, stored_result, duration = self.ctx, self.result, self.duration_s()

        def write(conn: Any) -> None:
            runs_store.abandon_running_sequences(conn, ctx.run_id, f"aborted: {reason}")
            runs_store.finish_run(conn, ctx.run_id, outcome=Outcome.ABORTED, reasons=[reason],
                                  duration_s=duration, result=stored_result, aborted_by=by)

        await self.store.write(write)


def _outbox(conn: Any, run_id: int) -> None:
    """Queue the run's full record (the same as GET /api/v1/runs/{id}) for the MES, in the
    transaction that finishes the run, so a finished run is never left undelivered."""
    payload = run_record(conn, run_id)
    if payload is None:
        raise RuntimeError(f"run {run_id} vanished while it was being finished")
    outbox_store.enqueue(conn, run_id, payload)
