"""`hil run`: one manoeuvre closed loop, with a summary of how it went."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from controller_svc.app import STRATEGIES
from controller_svc.params.store import overrides_from_file
from evaluation.runner import RunConfig, RunResult, run_in_process
from evaluation.service_pair import run_service_pair
from hil import argtypes
from hil.bus import BusError, add_bus_arguments, bus_config_from_args
from plant_svc.app import add_run_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--strategy", default="proposed", choices=STRATEGIES, help="control strategy")
    parser.add_argument("--params-file", metavar="JSON", type=argtypes.input_file,
                        help="controller parameters from this file (a calibration save, hil tune's best_params.json); "
                             "--param goes on top")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="controller parameter override (repeatable)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--in-process", action="store_true", help="no processes, no bus: the same codec in one loop")
    mode.add_argument("--realtime", action="store_true", help="the service pair in real time (default lockstep)")
    parser.add_argument("--out", metavar="NPZ", type=argtypes.output_path, help="save the plant and controller logs")
    add_bus_arguments(parser)


def summarise(result: RunResult) -> dict:
    log, ctl = result.log, result.controller
    err = log["yaw_rate_radps"] - ctl["omega_r_ref_radps"]
    return {
        "passed": result.passed, "completed": result.completed, "cone_strikes": result.cone_strikes,
        "spun": result.spun, "cycles": result.cycles,
        "max_abs_beta_deg": round(float(np.degrees(np.max(np.abs(log["beta_rad"])))), 3),
        "max_yaw_rate_error_degps": round(float(np.degrees(np.max(np.abs(err)))), 3),
        "rms_yaw_rate_error_degps": round(float(np.degrees(np.sqrt(np.mean(err ** 2)))), 3),
        "max_yaw_rate_degps": round(float(np.degrees(np.max(np.abs(log["yaw_rate_radps"])))), 3),
        "max_lateral_accel_g": round(float(np.max(np.abs(log["a_y_mps2"])) / 9.81), 3),
    }


def run(args) -> int:
    try:
        params = list(overrides_from_file(args.params_file)) if args.params_file else []
        for item in args.param:
            name, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"--param wants NAME=VALUE, got {item!r}")
            try:
                params.append((name.strip(), float(value)))
            except ValueError:
                raise ValueError(f"--param {item!r}: {value!r} is not a number") from None
        config = RunConfig(manoeuvre=args.manoeuvre, speed_kmh=args.speed, mu=args.mu, mu_est_bias=args.mu_bias,
                           strategy=args.strategy, seed=args.seed, noise=not args.no_noise, mass_kg=args.mass,
                           controller_params=tuple(params), grip=args.grip)
        t0 = time.perf_counter()
        if args.in_process:
            result = run_in_process(config)
        else:
            lockstep = not args.realtime
            result = run_service_pair(config, bus=bus_config_from_args(args, lockstep=lockstep), lockstep=lockstep)
        wall = time.perf_counter() - t0
    except (BusError, ValueError, RuntimeError) as exc:
        print(f"hil run: {exc}", file=sys.stderr)
        return 2
    summary = summarise(result)
    summary["wall_s"] = round(wall, 3)
    summary["sim_s"] = round(float(result.log["t_s"][-1]), 3)
    summary["mode"] = "in-process" if args.in_process else ("realtime" if args.realtime else "lockstep")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        np.savez(args.out, **{f"plant/{k}": v for k, v in result.log.items()},
                 **{f"controller/{k}": v for k, v in result.controller.items()})
    print(json.dumps(summary))
    return 0 if result.passed else 1
