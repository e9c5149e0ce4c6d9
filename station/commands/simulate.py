"""`srt-station simulate`: write the recording of a simulated SRT run (and its truth)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from station.cli import CommandError
from station.serials import serial_problem


def register(p: argparse.ArgumentParser) -> None:
    # The grade presets and Table 1 give the choices and defaults shown by --help.
    from station.sim.physics.grades import GRADES
    from station.srt.sequences import TABLE1_ORDER

    p.description = ("Simulate one unit through the SRT sequences on an imperfect fixture and "
                     "write the raw increments as a recording (docs/formats.md section 1).")
    p.add_argument("--out", required=True, metavar="REC.npz", help="recording file to write")
    p.add_argument("--grade", default="navigation", choices=sorted(GRADES),
                   help="sensor grade of the unit's errors and noise (default navigation)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--truth-out", metavar="TRUTH.json", help="write the unit's true errors here")
    p.add_argument("--sequences", default=",".join(TABLE1_ORDER),
                   help="comma-separated Table 1 ids (default: all 17)")
    p.add_argument("--rate-dps", type=float, default=30.0, help="rotation rate (default 30)")
    p.add_argument("--accel-dps2", type=float, default=60.0,
                   help="fixture acceleration (default 60)")
    p.add_argument("--sample-rate", type=float, default=1000.0, help="IMU rate, Hz (default 1000)")
    p.add_argument("--window-s", type=float, default=10.0, help="averaging window (default 10)")
    p.add_argument("--settle-s", type=float, default=2.0, help="settling time (default 2)")
    p.add_argument("--noise", choices=("on", "off", "drift"), default="on",
                   help="sensor noise: on (white noise and the grade's gyro drift, default), "
                   "off, or drift (the gyro drift alone, no white noise)")
    p.add_argument("--g-sensitivity", metavar="DEG_H_G", default=None,
                   help="gyro g-sensitivity: 'grade' for the grade's typical size, or a size "
                   "in deg/h/g (each of the 9 elements drawn with it)")
    p.add_argument("--accel-drift", action="store_true",
                   help="add the grade's Gauss-Markov accelerometer bias drift")
    p.add_argument("--quantization", action="store_true",
                   help="quantise the outputs to the grade's resolution (residual carried)")
    p.add_argument("--temperature-ramp", type=float, default=0.0, metavar="DEGC",
                   help="warm-up of the unit during the run, degC (bias ramps with the "
                   "grade's temperature coefficients; default 0: none)")
    p.add_argument("--realistic", action="store_true",
                   help="every effect of the grade at once: noise, gyro and accelerometer "
                   "drift, g-sensitivity, quantisation")
    p.add_argument("--fixture-error-mrad", type=float, default=1.0,
                   help="size of fixture tilts, angle errors and mounting (default 1.0)")
    p.add_argument("--latitude", type=float, default=45.0, help="site latitude, deg (default 45)")
    p.add_argument("--heading", type=float, default=30.0,
                   help="fixture heading from north, deg (default 30)")
    p.add_argument("--height", type=float, default=100.0, help="site height, m (default 100)")
    p.add_argument("--gravity", type=float, default=None,
                   help="surveyed gravity, m/s^2 (default: WGS-84 normal gravity)")
    p.add_argument("--serial", default="SIM-0001", help="unit serial number (default SIM-0001)")
    p.add_argument("--json", action="store_true", help="print one JSON summary, no progress")
    p.set_defaults(func=run)


def _sequence_ids(text: str) -> tuple[str, ...]:
    from station.srt.sequences import SEQUENCES, TABLE1_ORDER

    ids = tuple(s.strip() for s in text.split(",") if s.strip())
    if not ids:
        raise CommandError("--sequences is empty: give Table 1 ids such as 1,2,3")
    unknown = [s for s in ids if s not in SEQUENCES]
    if unknown:
        raise CommandError(
            f"unknown sequence id(s) {', '.join(unknown)}: Table 1 ids are {','.join(TABLE1_ORDER)}"
        )
    return ids


def run(args: argparse.Namespace) -> int:
    from station.progress import Progress
    from station.recording import save_recording
    from station.sim.physics import GRADES, NoiseModel, ScenarioConfig, simulate_run
    from station.srt.earth import Site

    ids = _sequence_ids(args.sequences)
    if not -90.0 <= args.latitude <= 90.0:
        raise CommandError(f"--latitude {args.latitude} is outside -90..90")
    if args.gravity is not None and not 9.7 <= args.gravity <= 9.9:
        raise CommandError(f"--gravity {args.gravity} is not an earth gravity (9.7..9.9 m/s^2)")
    for opt in ("heading", "height"):
        if not math.isfinite(getattr(args, opt)):
            raise CommandError(f"--{opt} must be a finite number")
    gs: float | bool | None = None
    if args.g_sensitivity is not None:
        if args.g_sensitivity == "grade":
            gs = True
        else:
            try:
                gs = float(args.g_sensitivity)
            except ValueError:
                raise CommandError(f"--g-sensitivity {args.g_sensitivity!r}: give 'grade' or "
                                   "a size in deg/h/g") from None
            if not (math.isfinite(gs) and gs >= 0):
                raise CommandError("--g-sensitivity must be a size >= 0 in deg/h/g")
    elif args.realistic:
        gs = True
    noise: bool | NoiseModel = args.noise == "on"
    if args.noise == "drift":
        g = GRADES[args.grade]
        noise = NoiseModel(0.0, 0.0, g.noise.gyro_bias_instability_radps, g.noise.bias_corr_time_s)
    problem = serial_problem(args.serial)
    if problem:
        raise CommandError(f"--serial: {problem}")
    try:
        config = ScenarioConfig(
            grade=args.grade,
            seed=args.seed,
            sequences=ids,
            rate_dps=args.rate_dps,
            accel_dps2=args.accel_dps2,
            sample_rate_hz=args.sample_rate,
            window_s=args.window_s,
            settle_s=args.settle_s,
            noise=noise,
            g_sensitivity=gs,
            accel_drift=args.accel_drift or args.realistic,
            quantization=args.quantization or args.realistic,
            temperature_ramp_c=args.temperature_ramp,
            fixture_error_rad=args.fixture_error_mrad * 1e-3,
            site=Site(args.latitude, args.height, args.heading, args.gravity),
            serial=args.serial,
        )
    except ValueError as e:
        raise CommandError(str(e)) from None
    out = Path(args.out)
    if not out.parent.exists():
        raise CommandError(f"cannot write {out}: directory {out.parent} does not exist")

    with Progress("simulating", total=len(ids), enabled=not args.json) as bar:
        rec, truth = simulate_run(config, lambda i, key: bar.update(i, f"sequence {ids[i - 1]}"))
    try:
        save_recording(out, rec)
        if args.truth_out:
            Path(args.truth_out).write_text(json.dumps(truth, indent=2) + "\n")
    except OSError as e:
        raise CommandError(f"cannot write output: {e.strerror or e}") from None

    samples = sum(len(s.t) for s in rec.sequences)
    summary = {
        "out": str(out),
        "truth_out": args.truth_out,
        "serial": rec.serial,
        "grade": args.grade,
        "seed": args.seed,
        "noise": args.noise,
        "effects": {"g_sensitivity": gs is not None and gs is not False,
                    "accel_drift": config.accel_drift, "quantization": bool(config.quantization),
                    "temperature_ramp_c": config.temperature_ramp_c},
        "sequences": [s.spec.id for s in rec.sequences],
        "samples": samples,
        "duration_s": samples / rec.sample_rate_hz,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"wrote {out}: {len(rec.sequences)} sequences, {samples} samples "
            f"({samples / rec.sample_rate_hz:.0f} s of data) of {args.grade} unit {rec.serial}",
            file=sys.stdout,
        )
        if args.truth_out:
            print(f"truth in {args.truth_out}")
    return 0
