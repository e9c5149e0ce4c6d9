"""`srt-station calibrate`: one whole calibration run, headless, with a progress display.

    srt-station calibrate --sim --serial SN [--grade G] [--seed N] [--speed X] [--db PATH]
                          [--profile FILE] [--json] [--resume] [--repeat K]
    srt-station calibrate --sim --slots 4 --serial SN-A,SN-B,SN-C,SN-D ...   # four units, one run
    srt-station calibrate --config station.toml --serial SN [--operator NAME] ...

--serial takes one serial number per slot of the fixture, separated by commas (an empty
entry is an empty slot); the slots are the config's `[[slots]]`, or `--slots N`
simulated units. With more than one slot --json prints one object with a result per
unit (`results`, by slot).

With --sim the fixture and IMU are simulators speaking their real protocols on loopback
and a pseudo-terminal; without it the station config names the real hardware.
--resume continues the newest interrupted run in the database (its serial, profile and,
on the simulator, its simulated unit) instead of starting a new one. --repeat K (with
--sim) calibrates the same simulated unit K times, new noise each run and the same truth,
and prints the unit's repeatability (station/repeatability.py).
Exit code 0 for PASS, 1 for FAIL, 3 for ABORTED (of several units or runs: the worst).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from station.cli import CommandError
from station.serials import serial_problem
from station.states import Outcome

if TYPE_CHECKING:
    from station.runner.run import CalibrationRun, RunOutcome
    from station.runner.service import StationService
    from station.verdict import VerdictTable

EXIT = {Outcome.PASS: 0, Outcome.FAIL: 1, Outcome.ABORTED: 3}


def register(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim", action="store_true", help="use the simulated fixture and IMU")
    p.add_argument("--serial", help="serial number of the unit, or one per slot separated "
                   "by commas (empty for an empty slot); not needed with --resume")
    p.add_argument("--slots", type=int, default=None,
                   help="simulated units on the fixture, each on its own pseudo-terminal "
                   "(--sim only; default 1)")
    p.add_argument("--operator", default="cli", help="who runs it (default: cli)")
    p.add_argument("--grade", default="navigation",
                   help="simulated unit grade: navigation, tactical, mems, consumer")
    p.add_argument("--seed", type=int, default=1, help="simulated unit and noise seed")
    p.add_argument("--speed", type=float, default=50.0,
                   help="simulated time per wall second (default 50)")
    p.add_argument("--rate", type=float, default=1000.0,
                   help="simulated IMU sample rate, Hz (default 1000, the KVH's usual rate)")
    p.add_argument("--db", help="database file (default: the config's, or var/station.db)")
    p.add_argument("--profile", help="product profile TOML (default profiles/default.toml)")
    p.add_argument("--config", help="station config TOML (required without --sim)")
    p.add_argument("--resume", action="store_true", help="resume the interrupted run")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--repeat", type=int, default=1, metavar="K",
                   help="with --sim: calibrate the same simulated unit K times (the same "
                        "truth, new noise each run) and print its repeatability")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from station.config import ConfigError
    from station.store import SchemaError

    try:
        return asyncio.run(_main(args))
    except (ConfigError, SchemaError, ValueError) as e:
        raise CommandError(str(e)) from e


async def _main(args: argparse.Namespace) -> int:
    from station.config import load_profile, load_station_config
    from station.fixture.errors import FixtureError
    from station.states import RunStatus
    from station.store import open_database
    from station.store import runs as runs_store
    from station.store.listing import RunFilter

    cfg = None
    if args.config:
        cfg = load_station_config(args.config)
    elif not args.sim:
        raise CommandError("give --sim for the simulator, or --config station.toml for the "
                           "real fixture and IMU")
    db_path = Path(args.db) if args.db else (cfg.database if cfg else Path("var/station.db"))
    db_path.parent.mkdir(parents=True, exist_ok=True)
    db = open_database(db_path)
    profile = load_profile(args.profile or (cfg.profile if cfg else None))
    resume_id: int | None = None
    grade, seed = args.grade, args.seed
    if args.resume:
        interrupted = (runs_store.interrupted_runs(db)
                       + runs_store.list_runs(db, RunFilter(status=RunStatus.RUNNING)))
        if not interrupted:
            raise CommandError(f"no interrupted run in {db_path} to resume")
        resume_id = int(interrupted[0]["id"])
        truth = interrupted[0].get("sim_truth")
        if args.sim and truth:
            grade, seed = truth.get("grade", grade), int(truth.get("seed", seed))
            if args.slots is None:  # the simulated fixture the run was made on
                args.slots = int(truth.get("slots", 1))
    elif not args.serial:
        raise CommandError("give --serial SN (or --resume)")
    slots = _slots(args, cfg)
    serials = _serials(args.serial, slots) if args.serial and resume_id is None else None
    if args.repeat < 1 or (args.repeat > 1 and (not args.sim or args.resume or slots > 1)):
        raise CommandError("--repeat K takes K >= 1, and K > 1 only with --sim, one slot and "
                           "a new run (not --resume)")

    service = await _build(args, cfg, db, profile, grade, seed, slots)
    try:
        try:
            await service.start()
        except FixtureError as e:
            raise CommandError(f"cannot start the station: {e}") from e
        outcomes = []
        if resume_id is not None:
            run_id = await service.resume(resume_id, args.operator)
            await _watch(service, run_id, quiet=args.json)
            outcomes += await service.wait_all()
        else:
            assert serials is not None
            # --repeat: the same simulated unit again and again: its noise goes on, its
            # truth stays.
            for _ in range(args.repeat):
                run_id = await service.start_fixture_run(serials, args.operator)
                await _watch(service, run_id, quiet=args.json)
                outcomes += await service.wait_all()
    finally:
        await service.stop()
    try:
        # The verdicts as stored, not recomputed.
        verdicts = [runs_store.solved_verdicts(db, o.run_id) for o in outcomes]
    finally:
        db.close()
    if slots > 1:
        return _report_units(args, outcomes, service, db_path, verdicts)
    if len(outcomes) == 1:
        return _report(args, outcomes[0], service, db_path, verdicts[0])
    return _report_repeat(args, outcomes, service, db_path, verdicts)


def _report_repeat(args: argparse.Namespace, outcomes: list[RunOutcome],
                   service: StationService, db_path: Path,
                   verdicts: list[VerdictTable | None]) -> int:
    """K runs of one simulated unit and its repeatability (station/repeatability.py)."""
    from station.repeatability import repeatability

    judged = [(o.run_id, t) for o, t in zip(outcomes, verdicts, strict=True) if t is not None]
    rep = repeatability(judged) if len(judged) >= 2 else None
    if args.json:
        print(json.dumps({
            "runs": [{"run_id": o.run_id, "outcome": o.outcome, "reasons": o.reasons,
                      "errors": (o.result or {}).get("errors"),
                      "sigma": (o.result or {}).get("sigma")} for o in outcomes],
            "repeatability": rep.as_dict() if rep is not None else None,
            "truth": service.sim.truth if service.sim is not None else None,
            "db": str(db_path)}, allow_nan=False))
    else:
        for o in outcomes:
            print(f"run {o.run_id}  unit {o.serial}: {o.outcome}"
                  + (f" ({'; '.join(o.reasons)})" if o.reasons else ""))
        if rep is None:
            print("repeatability: fewer than two runs have a solution")
        else:
            print(f"repeatability over {len(rep.run_ids)} runs (ratio = std across runs / "
                  "mean reported sigma; near 1: honest):")
            for p in rep.parameters:
                if p.ratio is not None:
                    print(f"  {p.name:5s} std {p.std / p.display_scale:10.4g} "  # type: ignore[operator]
                          f"sigma {p.mean_sigma / p.display_scale:10.4g} {p.display_unit:5s} "  # type: ignore[operator]
                          f"ratio {p.ratio:5.2f} +/- {p.ratio_tolerance:.2f}")
        print(f"database {db_path}")
    sys.stdout.flush()
    return max(EXIT[o.outcome] for o in outcomes)


def _slots(args: argparse.Namespace, cfg: Any) -> int:
    """The fixture's slots: the config's [[slots]], or --slots simulated units."""
    if args.slots is not None:
        if not args.sim:
            raise CommandError("--slots is for the simulator (--sim); a real fixture's slots "
                               "are the station config's [[slots]]")
        if not 1 <= args.slots <= 64:
            raise CommandError(f"--slots {args.slots}: give 1 to 64 simulated units")
        return int(args.slots)
    return len(cfg.slots) if cfg is not None and not args.sim else 1


def _serials(text: str, slots: int) -> list[str | None]:
    """`SN-A,SN-B,,SN-D` -> one serial per slot (None for an empty one), checked against `slots`."""
    serials = [s.strip() or None for s in text.split(",")]
    if len(serials) != slots:
        raise CommandError(
            f"--serial gives {len(serials)} serial number{'s' if len(serials) != 1 else ''} "
            f"for {slots} slot{'s' if slots != 1 else ''}: give one per slot, separated by "
            "commas (leave an entry empty for an empty slot, e.g. SN-A,,SN-C,SN-D)")
    if not any(serials):
        raise CommandError("--serial names no unit: give the serial number of at least one")
    for i, serial in enumerate(serials, start=1):
        problem = serial_problem(serial) if serial is not None else None
        if problem:
            raise CommandError(f"--serial{f' (slot {i})' if slots > 1 else ''}: {problem}")
    return serials


async def _build(args: argparse.Namespace, cfg: Any, db: Any, profile: Any, grade: str,
                 seed: int, slots: int) -> StationService:
    if args.sim:
        from station.runner.sim import build_sim_station

        # With --config the simulated station is that station: its site and its name
        # (the name runs are stored under, and the fleet checks against the push token).
        service = await build_sim_station(db, profile, grade, seed, args.speed,
                                          sample_rate_hz=args.rate,
                                          site=cfg.site if cfg else None, slots=slots,
                                          **({"station_name": cfg.station_name} if cfg else {}))
        if cfg is not None:
            service.raw_buffer_s = cfg.raw_buffer_s
        return service
    from station.fixture.client import ModbusFixture
    from station.imu.reader import SerialImuReader
    from station.runner.service import StationService

    return StationService(db, ModbusFixture(cfg.fixture),
                          [SerialImuReader(s) for s in cfg.slots],
                          station_name=cfg.station_name, site=cfg.site, profile=profile,
                          station_config=cfg.body, raw_buffer_s=cfg.raw_buffer_s)


async def _watch(service: StationService, run_id: int, quiet: bool) -> RunOutcome:
    from station.progress import Progress

    run = service.current
    assert run is not None and run.lead is not None
    lead = run.lead.live  # the step and outcome shown are the lowest slot's
    units = max(1, len(run.units))
    total = max(1, len(run.profile.sequences)) * units

    async def draw() -> None:
        with Progress("calibrating", total, enabled=not quiet) as bar:
            while not run.done.is_set():
                done = sum(1 for u in run.units for t in u.live.tiles.values()
                           if t["state"] == "done")
                bar.update(done, lead.step)
                await asyncio.sleep(0.2)
            bar.update(total, lead.outcome or "")

    task = asyncio.create_task(draw())
    try:
        return await service.wait(run_id)
    finally:
        await task


def _unit_result(o: RunOutcome, verdicts: VerdictTable | None) -> dict[str, Any]:
    r = o.result or {}
    return {
        "run_id": o.run_id, "serial": o.serial, "outcome": o.outcome, "reasons": o.reasons,
        "errors": r.get("errors"), "sigma": r.get("sigma"),
        "gyro_bias_radps": r.get("gyro_bias_radps"), "coefficients": r.get("coefficients"),
        "residual_rms_mps2": r.get("residual_rms_mps2"), "duration_s": o.duration_s,
        "verdicts": None if verdicts is None else verdicts.as_dict(),
    }


def _schedule(run: CalibrationRun) -> dict[str, Any] | None:
    """The fixture run's schedule (its units share it; the lowest slot's is shown)."""
    lead = run.lead
    return None if lead is None or lead.live.schedule is None else lead.live.schedule.summary()


def _report_units(args: argparse.Namespace, outcomes: list[RunOutcome],
                  service: StationService, db_path: Path,
                  verdicts: list[VerdictTable | None]) -> int:
    """Several units: one result per unit, by slot."""
    run = service.current
    assert run is not None
    slot_of = {u.run_id: u.slot for u in run.units}
    results = []
    for o, v in zip(outcomes, verdicts, strict=True):
        res = {"slot": slot_of.get(o.run_id), **_unit_result(o, v)}
        if args.sim and service.sim is not None:
            res["truth"] = service.sim.truths[int(res["slot"]) - 1]
        if o.resumed:
            res["resumed"], res["sequences_reused"] = True, o.sequences_reused
        results.append(res)
    out: dict[str, Any] = {"fixture_run_id": run.fixture_run_id, "slots": service.slots,
                           "results": results, "db": str(db_path)}
    if (schedule := _schedule(run)) is not None:
        out["schedule"] = schedule
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(f"fixture run {run.fixture_run_id}: {len(results)} units")
        for res in results:
            print(f"  slot {res['slot']}  run {res['run_id']}  unit {res['serial']}: "
                  f"{res['outcome']}")
            for reason in res["reasons"]:
                print(f"    - {reason}")
        print(f"database {db_path}")
    sys.stdout.flush()
    return max(EXIT[o.outcome] for o in outcomes)


def _report(args: argparse.Namespace, o: RunOutcome, service: StationService,
            db_path: Path, verdicts: VerdictTable | None) -> int:
    out: dict[str, Any] = _unit_result(o, verdicts)
    out["db"] = str(db_path)
    if service.current is not None and (schedule := _schedule(service.current)) is not None:
        out["schedule"] = schedule
    if o.resumed:
        out["resumed"] = True
        out["sequences_reused"] = o.sequences_reused
    if args.sim and service.sim is not None:
        out["truth"] = service.sim.truth
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(f"run {o.run_id}  unit {o.serial}: {o.outcome}"
              + (f" (resumed, {o.sequences_reused} sequences reused)" if o.resumed else ""))
        for reason in o.reasons:
            print(f"  - {reason}")
        if "schedule" in out:
            sc = out["schedule"]
            print(f"schedule: {sc['duration_s']:.0f} s planned against {sc['naive_duration_s']:.0f}"
                  f" s naive ({sc['shared_windows']} shared windows)")
        print(f"station time {o.duration_s:.0f} s; database {db_path}")
    sys.stdout.flush()
    return EXIT[o.outcome]
