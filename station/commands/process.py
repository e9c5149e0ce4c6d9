"""`srt-station process RECORDING.npz`: calibrate offline from a recording.

Output and exit codes: docs/formats.md section 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from station.cli import CommandError

if TYPE_CHECKING:
    from station.recording import Recording
    from station.srt.pipeline import ProcessingOptions, ProcessResult, SequenceData


def register(p: argparse.ArgumentParser) -> None:
    p.description = ("Measure every sequence of a recording, solve and iterate; print the "
                     "24 SRT errors of the recorded data with their one-sigma uncertainty.")
    p.add_argument("recording", help="recording file (docs/formats.md section 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--iterations", type=int, default=None, metavar="N",
                   help="re-processing passes at most (1 = the plain linear method; default 6, "
                   "or the profile's)")
    p.add_argument("--profile", metavar="FILE",
                   help="product profile (TOML) whose [processing] settings, averaging and "
                   "iterations to use (options given here override them)")
    p.add_argument("--g-sensitivity", action="store_true", default=None,
                   help="also estimate the gyro g-sensitivity matrix (gxx ... gzz)")
    p.add_argument("--no-birge", action="store_true",
                   help="report the sigmas of the noise model alone, not widened when the "
                   "scatter exceeds it")
    p.add_argument("--coefficients", metavar="FILE",
                   help="JSON coefficient set to start from (default nominal)")
    p.add_argument("--coefficients-out", metavar="FILE",
                   help="write the new coefficient set (JSON) to FILE")
    p.add_argument("--truth", metavar="FILE",
                   help="truth JSON of a simulated unit (from `simulate --truth-out`): "
                   "also print the difference")
    p.add_argument("--averaging", choices=("mean", "average_of_averages"), default=None)
    p.add_argument("--down-form", choices=("norm", "projection"), default="norm",
                   help="down measurement: g - |a| (default) or u_Dwn . a + g")
    p.add_argument("--gyro-bias", choices=("drift", "start_window", "none"), default=None,
                   help="drift (default): each sequence's gyro bias from its start window, "
                   "changing to its end window as both windows show; start_window: constant "
                   "over the sequence; none: trust the coefficients")
    p.add_argument("--heading", choices=("orientation", "sequence"), default="orientation",
                   help="solve the azimuth of the earth-rate frame once per start orientation "
                   "(default) or per sequence (then the gyro bias defaults to start_window: "
                   "the drift model needs the azimuth per orientation)")
    p.add_argument("--no-level", action="store_true",
                   help="do not level the earth-rate frame with the start window")
    p.add_argument("--coning", action="store_true", help="apply the coning correction")
    p.add_argument("--sensitivity", choices=("data", "nominal"), default="data",
                   help="linearise about the measured motion (default) or the nominal one")
    p.set_defaults(func=run)


def sequence_data(rec: Recording) -> list[SequenceData]:
    """The processing inputs of every sequence of a recording."""
    from station.srt.pipeline import SequenceData

    return [
        SequenceData(s.key, s.spec, s.t, s.dtheta, s.dv, s.start_window_s, s.end_window_s,
                     s.rate_dps)
        for s in rec.sequences
    ]


def _read_json(path: str, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise CommandError(f"{what} file {path} not found") from None
    except (OSError, ValueError) as e:
        raise CommandError(f"{what} file {path} is not readable JSON: {e}") from None


def options_from_args(args: argparse.Namespace) -> ProcessingOptions:
    """The processing options: the profile's (with --profile) or the defaults, overridden by
    the options given on the command line."""
    from dataclasses import replace

    from station.srt.pipeline import ProcessingOptions

    if args.iterations is not None and args.iterations < 1:
        raise CommandError("--iterations must be at least 1")
    base = ProcessingOptions()
    if getattr(args, "profile", None):
        # Only with a profile: the configuration module and its TOML parser cost a fresh
        # process's start-up time.
        from station.config import ConfigError, load_profile
        from station.runner.context import processing_options

        try:
            base = processing_options(load_profile(args.profile))
        except ConfigError as e:
            raise CommandError(str(e)) from None
    gyro_bias = args.gyro_bias or base.gyro_bias
    if args.heading == "sequence" and args.gyro_bias is None:
        gyro_bias = "start_window"  # the drift model needs the azimuth per orientation
    try:
        return replace(
            base,
            measure=replace(
                base.measure,
                averaging=args.averaging or base.measure.averaging,
                down_form=args.down_form, level=not args.no_level, coning=args.coning,
                gyro_bias=gyro_bias, heading=args.heading,
            ),
            max_iterations=args.iterations or (base.max_iterations if args.profile else 6),
            sensitivity=args.sensitivity,
            g_sensitivity=bool(args.g_sensitivity) or base.g_sensitivity,
            birge=base.birge and not args.no_birge,
        )
    except ValueError as e:
        raise CommandError(str(e)) from None


def result_json(result: ProcessResult) -> dict[str, Any]:
    """The docs/formats.md `process --json` object: errors, sigma, gyro_bias_radps,
    iterations, residual_rms_mps2, sequences, unobservable, the chi-square test and the
    sigma scale, confounded combinations, noise figures (plus the coefficient set)."""
    return result.as_dict()


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: `srt-station --help` and the other commands do not
    # pay for numpy and the SRT pipeline.

    from station.malloc import keep_freed_memory
    from station.progress import Progress
    from station.recording import RecordingError, load_recording
    from station.srt.compensation import CoefficientSet
    from station.srt.measurements import MeasurementError
    from station.srt.pipeline import process
    from station.srt.solver import SolveError

    keep_freed_memory()  # the arrays' temporaries reuse memory instead of faulting it in
    try:
        rec = load_recording(args.recording)
    except RecordingError as e:
        raise CommandError(str(e)) from None
    options = options_from_args(args)
    start = None
    if args.coefficients:
        try:
            start = CoefficientSet.from_dict(_read_json(args.coefficients, "coefficients"))
        except ValueError as e:
            raise CommandError(f"coefficients file {args.coefficients}: {e}") from None
    truth = None
    if args.truth:
        t = _read_json(args.truth, "truth")
        truth = t.get("errors") if isinstance(t, dict) else None
        if not isinstance(truth, dict):
            raise CommandError(f"truth file {args.truth} has no 'errors' object")
        truth = {**truth, **(t.get("g_sensitivity") or {})}
    data = sequence_data(rec)
    try:
        with Progress("processing", 1.0, enabled=not args.json) as bar:
            result = process(data, rec.site, options, start,
                             progress=lambda f, note: bar.update(f, note))
    except (MeasurementError, SolveError) as e:
        raise CommandError(f"{args.recording}: {e}") from None
    if args.coefficients_out:
        Path(args.coefficients_out).write_text(json.dumps(result.coefficients.as_dict(), indent=2))
    if args.json:
        out = result_json(result)
        if truth is not None:
            out["truth_difference"] = {n: out["errors"][n] - float(truth.get(n, 0.0))
                                       for n in out["errors"]}
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
    else:
        _print_table(args, rec, data, result, truth)
    if not result.converged:  # the result is printed, but it is not a calibration
        raise CommandError(f"{args.recording}: {result.stop_reason}", code=3)
    return 0


def _print_table(args: argparse.Namespace, rec: Recording, data: list[SequenceData],
                 result: ProcessResult, truth: dict[str, Any] | None) -> None:
    import numpy as np

    from station.srt.params import GROUP_OF
    from station.srt.report import fit_line, noise_table, observability_lines, parameter_table

    print(f"recording {args.recording}: unit {rec.serial}, {len(data)} sequences, "
          f"{rec.sample_rate_hz:g} Hz, g = {rec.site.g:.6f} m/s^2")
    print(parameter_table(result.errors, result.sigma, truth))
    b = result.gyro_bias_radps
    print(f"gyro bias (mean of sequences): {np.rad2deg(b['bx']) * 3600:+.4f} "
          f"{np.rad2deg(b['by']) * 3600:+.4f} {np.rad2deg(b['bz']) * 3600:+.4f} deg/h")
    if result.gyro_bias_mode == "drift":
        rrw = result.as_dict()["gyro_drift"]["rate_random_walk_deg_h_rt_h"]
        print(f"gyro bias drift over the sequences: rate random walk {rrw:.3g} deg/h/sqrt(h)")
    print(f"iterations {result.iterations}: {result.stop_reason}")
    print(f"residual rms {result.residual_rms_mps2:.3e} m/s^2, "
          + fit_line(result.chi2, result.dof, result.p_value, result.consistent,
                     result.birge_ratio, result.sigma_scale))
    for line in observability_lines(result.observability, result.held_prior_sigma):
        print(line)
    for w in result.warnings:
        print(f"warning: {w}")
    print(noise_table(result.noise))
    if truth is not None:
        names = list(result.errors)
        scale = np.array([GROUP_OF[n].display_scale for n in names])
        diff = (np.array([result.errors[n] for n in names])
                - np.array([float(truth.get(n, 0.0)) for n in names])) / scale
        print(f"difference from truth: max {np.max(np.abs(diff)):.3f}, rms "
              f"{np.sqrt(np.mean(diff**2)):.3f} ppm / urad / ug (deg/h/g)")
