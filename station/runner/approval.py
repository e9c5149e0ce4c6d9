"""An engineer's approval of a run: judged again, by the one judge, with the approver.

    table = approve_run(conn, run_id, set_id, by="ada")   # on a write transaction

When the set's stored verdict table has rows waiting for an approval, the stored result
(`runs.result`) is judged again under the profile the run used (`runs.profile`) with
`approved_by`: rows an engineer may approve (`on_fail = approval`,
such as an inconsistent fit under `[limits] inconsistent_fit = "approval"`) keep their
failure and name the approver, and no longer block. The coefficient set gets that table,
its approver and `passed`; a run that now passes becomes PASS with the table's reasons
(none), and its updated record is queued for the MES, all in the caller's transaction.
A set without such rows (one that passed, or that fails on something no approval can
lift, such as a parameter out of its limit) is recorded as approved with its table as
judged (the engineer's decision makes it the unit's current set), and the run keeps its
outcome.
"""

from __future__ import annotations

import json
import sqlite3

from station.config import ConfigError, profile_from_dict
from station.mes.records import run_record
from station.states import Outcome
from station.store import outbox as outbox_store
from station.store import runs as runs_store
from station.verdict import StoredSolution, VerdictTable, judge


class ApprovalError(ValueError):
    """The run cannot be approved; the message says why and what to do."""


def approve_run(conn: sqlite3.Connection, run_id: int, set_id: int, by: str) -> VerdictTable:
    """Approve coefficient set `set_id` of run `run_id` as `by`; returns the new table."""
    row = conn.execute(
        "SELECT r.profile, r.result, r.outcome, cs.kind, cs.approved_by, cs.errors, "
        "cs.sigma, cs.verdicts FROM runs r JOIN coefficient_sets cs ON cs.run_id = r.id "
        "WHERE r.id = ? AND cs.id = ?", (run_id, set_id)).fetchone()
    if row is None:
        raise LookupError(f"Run {run_id} has no coefficient set {set_id}.")
    if row["approved_by"]:
        raise ApprovalError(f"Coefficient set {set_id} was already approved by "
                            f"{row['approved_by']}.")
    if row["kind"] != "solved":
        raise ApprovalError(f"Coefficient set {set_id} is a {row['kind']} set: only the "
                            "set a run solved can be approved.")
    stored = runs_store.set_verdicts(row)
    if not stored.needs_approval:
        # Nothing an approval lifts: the engineer's decision is recorded beside the table
        # as judged (it makes the set the unit's current one); the run keeps its outcome.
        runs_store.approve_coefficient_set(conn, set_id, by)
        return stored
    try:
        profile = profile_from_dict(json.loads(row["profile"] or "{}"),
                                    f"run {run_id}'s stored profile")
        result = json.loads(row["result"] or "null")
        solution = StoredSolution.from_result(result)
    except (ConfigError, ValueError) as e:
        raise ApprovalError(f"Run {run_id} cannot be judged again for the approval: {e}") \
            from None
    left = (result.get("verification") or {}).get("errors_left")
    table = judge(profile, solution, verification_left=left, approved_by=by)
    runs_store.approve_coefficient_set(conn, set_id, by, table)
    if table.passed and row["outcome"] == Outcome.FAIL:
        runs_store.set_outcome(conn, run_id, Outcome.PASS, table.reasons)
        payload = run_record(conn, run_id)
        assert payload is not None
        outbox_store.enqueue(conn, run_id, payload)
    return table
