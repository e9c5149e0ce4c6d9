"""`srt-station design`: predicted accuracy of a test plan (issue 2 item 8)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING

from station.cli import CommandError

if TYPE_CHECKING:
    from station.srt.design import DesignResult, NoiseSpec, TestPlan


def register(p: argparse.ArgumentParser) -> None:
    # The grade presets and Table 1 give the choices and defaults shown by --help.
    from station.sim.physics.grades import GRADES
    from station.srt.sequences import TABLE1_ORDER

    p.description = ("Predict the one-sigma uncertainty of each SRT parameter for a set of "
                     "sequences, windows, rates and a sensor noise grade, next to the full "
                     "Table 1 plan.")
    p.add_argument("--grade", choices=sorted(GRADES), default="navigation",
                   help="sensor noise grade (default navigation)")
    p.add_argument("--arw", type=float, metavar="DEG_PER_SQRT_H",
                   help="gyro angle random walk, overrides the grade")
    p.add_argument("--vrw", type=float, metavar="MPS_PER_SQRT_H",
                   help="accelerometer velocity random walk (m/s/sqrt(h)), overrides the grade")
    p.add_argument("--sequences", default=",".join(TABLE1_ORDER),
                   help="comma-separated Table 1 ids (default all 17)")
    p.add_argument("--window-s", type=float, default=10.0)
    p.add_argument("--settle-s", type=float, default=2.0)
    p.add_argument("--rate-dps", type=float, default=30.0)
    p.add_argument("--accel-dps2", type=float, default=60.0)
    p.add_argument("--repeats", type=int, default=1, help="times the set is run")
    p.add_argument("--averaging", choices=("mean", "average_of_averages"), default="mean")
    p.add_argument("--latitude", type=float, default=45.0)
    p.add_argument("--g-sensitivity", action="store_true",
                   help="the plan also estimates the gyro g-sensitivities (gxx ... gzz)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def _noise(args: argparse.Namespace) -> NoiseSpec:
    import numpy as np

    from station.sim.physics.grades import grade
    from station.srt.design import NoiseSpec

    gn = grade(args.grade).noise
    arw = gn.arw_rad_per_sqrt_s if args.arw is None else np.deg2rad(args.arw) / 60.0
    vrw = gn.vrw_mps_per_sqrt_s if args.vrw is None else args.vrw / 60.0
    if arw < 0 or vrw < 0:
        raise CommandError("--arw and --vrw must be >= 0")
    return NoiseSpec(float(arw), float(vrw))


def _plan(args: argparse.Namespace) -> TestPlan:
    from station.srt.design import TestPlan
    from station.srt.sequences import SEQUENCES, TABLE1_ORDER, SequenceError

    ids = [s.strip() for s in args.sequences.split(",") if s.strip()]
    unknown = [s for s in ids if s not in SEQUENCES]
    if unknown:
        raise CommandError(f"unknown sequence(s) {', '.join(unknown)}; Table 1 ids are "
                           + ", ".join(TABLE1_ORDER))
    try:
        return TestPlan(tuple(SEQUENCES[s] for s in ids), args.window_s, args.settle_s,
                        args.rate_dps, args.accel_dps2, args.repeats)
    except (ValueError, SequenceError) as e:
        raise CommandError(str(e)) from None


def _as_json(r: DesignResult) -> dict:
    from station.srt.observability import held_prior_sigma

    obs = r.observability
    return {"sigma": r.sigma, "duration_s": r.duration_s, "sequences": r.n_sequences,
            "unobservable": list(r.unobservable),
            "confounded": [c.as_dict() for c in obs.confounded] if obs is not None else [],
            "held_prior_sigma": {n: float(v) for n, v in zip(
                r.unobservable, held_prior_sigma(None, r.unobservable), strict=True)}}


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from station.srt.design import TestPlan, predicted_sigma
    from station.srt.earth import Site
    from station.srt.measurements import MeasureOptions
    from station.srt.observability import held_prior_sigma
    from station.srt.params import ALL_GROUPS, GROUP_OF
    from station.srt.report import observability_lines
    from station.srt.sequences import SEQUENCES, TABLE1_ORDER

    noise = _noise(args)
    plan = _plan(args)
    site = Site(args.latitude)
    opts = MeasureOptions(averaging=args.averaging)
    result = predicted_sigma(plan, noise, site, opts, g_sensitivity=args.g_sensitivity)
    base = predicted_sigma(TestPlan(tuple(SEQUENCES[s] for s in TABLE1_ORDER)), noise, site,
                           g_sensitivity=args.g_sensitivity)
    if args.json:
        json.dump({"plan": _as_json(result), "baseline": _as_json(base),
                   "noise": {"arw_rad_per_sqrt_s": noise.arw_rad_per_sqrt_s,
                             "vrw_mps_per_sqrt_s": noise.vrw_mps_per_sqrt_s}}, sys.stdout)
        print()
        return 0
    print(f"noise: ARW {np.rad2deg(noise.arw_rad_per_sqrt_s) * 60:.4g} deg/sqrt(h), "
          f"VRW {noise.vrw_mps_per_sqrt_s * 60:.4g} m/s/sqrt(h)")
    print(f"plan: {result.n_sequences} sequences, about {result.duration_s / 60:.1f} min; "
          f"baseline (Table 1, 10 s windows): {base.duration_s / 60:.1f} min")
    print(f"{'param':<6} {'sigma':>10} {'baseline':>10} {'ratio':>7}  unit")
    for group in ALL_GROUPS:
        if group.names[0] not in result.sigma:
            continue
        print(f"-- {group.title}")
        for name in group.names:
            s, b = result.sigma[name], base.sigma[name]
            scale = GROUP_OF[name].display_scale
            ss = "         -" if s is None else f"{s / scale:10.3f}"
            bs = "         -" if b is None else f"{b / scale:10.3f}"
            ratio = "      -" if s is None or not b else f"{s / b:7.2f}"
            print(f"{name:<6} {ss} {bs} {ratio}  {group.display_unit}")
    prior = dict(zip(result.unobservable, held_prior_sigma(None, result.unobservable),
                     strict=True))
    for line in observability_lines(result.observability, prior):
        print(line)
    return 0
