"""Coarse max-passing-speed search of the closed loop (real plant, real controller, CAN codec, no bus).

For each course and strategy, the speed is raised in ``--step`` km/h steps from ``--start`` until the
first failure (cone strike, spin or not completed); the max passing speed is the last speed passed.
Also prints, per run at the limit, the peak |a_y|/g, y_max and strikes, so one can see whether the
driver or the vehicle set the limit.

    .venv/bin/python scripts/driver_study.py                       # all courses, all strategies
    .venv/bin/python scripts/driver_study.py --course hdlc --strategy passive --step 5 --refine
    --refine: after the coarse search, step 1 km/h from the last pass to the first failure.
The plant runs its default driver (DriverParams(): optimal preview with a planned steering profile on
the body-aware clearance line of plan_driver_line; PHYSICS.md, "Driver").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.runner import STRATEGIES, RunConfig, run_in_process

G = 9.81
COURSES = {"hdlc": (40.0, 160.0), "slalom": (40.0, 120.0), "ldlc": (20.0, 80.0)}


def summary(r) -> str:
    ay = np.abs(np.asarray(r.log["a_y_mps2"])).max() / G
    y = np.asarray(r.log["y_m"])
    return (f"pass={r.passed!s:5} strikes={r.cone_strikes:2d} spun={r.spun!s:5} done={r.completed!s:5} "
            f"|a_y|max={ay:.2f} g y=[{y.min():+.2f},{y.max():+.2f}] m "
            f"beta_max={np.degrees(r.max_abs_beta_rad):.1f} deg")


def search(course: str, strategy: str, start: float, stop: float, step: float, noise: bool, verbose: bool):
    last_pass, last_run = None, None
    v = start
    while v <= stop + 1e-9:
        r = run_in_process(RunConfig(manoeuvre=course, strategy=strategy, speed_kmh=v, noise=noise))
        if verbose:
            print(f"    {course:6} {strategy:8} {v:5.0f} km/h {summary(r)}", flush=True)
        if not r.passed:
            return last_pass, last_run, v, r
        last_pass, last_run = v, r
        v += step
    return last_pass, last_run, None, None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--course", choices=sorted(COURSES), action="append")
    ap.add_argument("--strategy", choices=STRATEGIES, action="append")
    ap.add_argument("--step", type=float, default=5.0)
    ap.add_argument("--start", type=float, default=None, help="override the course's start speed [km/h]")
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--refine", action="store_true", help="1 km/h steps between the last pass and the first failure")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    for course in args.course or ("hdlc", "slalom", "ldlc"):
        lo, hi = COURSES[course]
        lo = args.start if args.start is not None else lo
        for strategy in args.strategy or STRATEGIES:
            vp, rp, vf, rf = search(course, strategy, lo, hi, args.step, not args.no_noise, args.verbose)
            head = f"{course:6} {strategy:8}"
            if vp is None:
                print(f"{head} fails already at {lo:.0f} km/h: {summary(rf)}", flush=True)
                continue
            if args.refine and vf is not None and args.step > 1.0:
                vp2, rp2, vf2, rf2 = search(course, strategy, vp + 1.0, vf - 1.0, 1.0, not args.no_noise, args.verbose)
                if vp2 is not None:
                    vp, rp = vp2, rp2
                if vf2 is not None:
                    vf, rf = vf2, rf2
            print(f"{head} max pass {vp:5.0f} km/h: {summary(rp)}", flush=True)
            if vf is not None:
                print(f"{'':15} fails at {vf:5.0f} km/h: {summary(rf)}", flush=True)
            else:
                print(f"{'':15} no failure up to {hi:.0f} km/h", flush=True)


if __name__ == "__main__":
    main()
