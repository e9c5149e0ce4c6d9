"""Retention against the fleet: which old runs' raw data the fleet holds, and removing
those (station.store.prune does the removing; this module asks the fleet).

    held = confirmed(runs, fleet_url, token)     # {run id: sha256} the fleet holds, equal
    pruned = prune_held(db, before, fleet_url, token)   # what `[storage] keep_raw_days` does

A run counts as held only when the fleet's SHA-256 of its stored copy (made from the
stored bytes, station.mes.fleet.held_digest) equals the station's recording digest. The
automatic pruning of `serve` (`[storage] keep_raw_days`) never forces and never VACUUMs
(that would hold a calibration's writes for the whole file): the pages freed are reused
by the next runs' raw data, so the file stops growing; `db prune` VACUUMs.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import UTC, datetime, timedelta

from station.mes.fleet import FleetUnavailable, held_digest
from station.store import Database
from station.store import prune as prune_store

log = logging.getLogger(__name__)

#: How often `serve` looks for raw data to prune with `[storage] keep_raw_days`, s.
EVERY_S = 3600.0


def confirmed(runs: list[prune_store.Candidate], fleet_url: str, token: str) -> dict[int, str]:
    """{run id: sha256} of the runs whose very recording the fleet holds. Raises
    FleetUnavailable when the fleet does not answer (then nothing may be pruned)."""
    held = {}
    for c in runs:
        if c.sha256 is None:
            continue
        sha = held_digest(fleet_url, token, c.run_id)
        if sha is not None and sha == c.sha256:
            held[c.run_id] = sha
    return held


def prune_held(db: Database, before: str, fleet_url: str, token: str) -> list[int]:
    """Remove the raw data of runs ended before `before` that the fleet holds; their ids."""
    runs = prune_store.candidates(db, before)
    held = confirmed(runs, fleet_url, token)
    for c in runs:
        if c.run_id in held:
            prune_store.prune_run(db, c, fleet_url=fleet_url, fleet_sha256=held[c.run_id])
    return [c.run_id for c in runs if c.run_id in held]


async def keep_raw_days(db: Database, days: float, fleet_url: str, token: str, *,
                        every_s: float = EVERY_S) -> None:
    """Prune, every `every_s`, the raw data older than `days` days that the fleet holds."""
    while True:
        before = (datetime.now(UTC) - timedelta(days=days)).isoformat().replace("+00:00", "Z")
        try:
            done = await asyncio.to_thread(prune_held, db, before, fleet_url, token)
            if done:
                log.info("raw data of runs %s (ended before %s, held by the fleet %s) "
                         "pruned", done, before, fleet_url)
        except FleetUnavailable as e:
            log.warning("automatic pruning skipped: %s", e)
        except Exception:  # retention must never take the station down
            log.exception("automatic pruning failed")
        await asyncio.sleep(every_s)
