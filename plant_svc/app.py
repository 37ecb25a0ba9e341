"""`hil plant run`: run the plant service on the bus for one manoeuvre, or for many with `--batch`.

With `--batch` (lockstep only) the process stays up and runs manoeuvres as they are ordered, one JSON line
each on standard input: `{"id": ID, "run": [ARGS...]}`, where ARGS are this command's manoeuvre options and
`--out`/`--command-timeout` (for example `["--manoeuvre", "hdlc", "--speed", "90", "--out", "/tmp/r1"]`). Each
run answers with one JSON line on standard output, `{"id": ID, ...summary}`, after its files are written, or
`{"id": ID, "error": "..."}` when the order is malformed. End of input ends the process.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
from dataclasses import asdict

import numpy as np

from hil import argtypes
from hil.bus import BusError, add_bus_arguments, bus_config_from_args, open_bus
from hil.contract import load_codec
from hil.core.types import MU_MAX, MU_MIN
from hil.orders import ArgvParser, argv_of, serve_orders
from hil.proc import stop_on_signals
from hil.run_files import write_run_files
from hil.timing import add_realtime_arguments, apply_realtime_arguments
from plant_svc.core.manoeuvres import SCENARIOS, get_scenario
from plant_svc.core.params import PAPER_FRICTION_SCALE
from plant_svc.factory import GRIPS, check_mu_hat, entry_speed_mps, make_plant
from plant_svc.node import PlantNode, PlantNodeConfig
from plant_svc.service import PlantService

_MU = argtypes.number(float, lo=MU_MIN, hi=MU_MAX)
_SEED = argtypes.number(int, lo=0, hi=2**32 - 1)


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Manoeuvre options shared by `hil plant run` and `hil run`."""
    parser.add_argument("--manoeuvre", default="hdlc", choices=sorted(SCENARIOS),
                        help="manoeuvre (default hdlc = ISO 3888-1)")
    parser.add_argument("--speed", type=argtypes.kmh, metavar="KMH",
                        help="entry speed in km/h, (0, 250] (default: the scenario's)")
    parser.add_argument("--mu", type=_MU, metavar="MU",
                        help=f"road adhesion, [{MU_MIN:g}, {MU_MAX:g}] (default: the scenario's)")
    parser.add_argument("--mu-bias", type=argtypes.number(float, lo=-1.2, hi=1.2), default=0.0, metavar="B",
                        help="mu-hat = mu + bias, which must stay within [0, 1.2] (default 0)")
    parser.add_argument("--mass", type=argtypes.number(float, lo=500, hi=5000, unit="kg"), metavar="KG",
                        help="plant vehicle mass, 500..5000 kg (default 1830)")
    parser.add_argument("--seed", type=_SEED, default=0, metavar="S", help="noise seed (default 0)")
    parser.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    parser.add_argument("--grip", choices=GRIPS, default="physical",
                        help="plant tyre grip calibration: physical (tyre mu = road mu, Table 1 as measured; "
                             f"default) or paper (tyre mu = {PAPER_FRICTION_SCALE:g} x road mu, the paper's CarSim "
                             "envelope; the controller's mu-hat stays the road's; docs/evaluation.md)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_arguments(parser)
    parser.add_argument("--lockstep", action="store_true",
                        help="virtual time: wait for each answer (default: real time)")
    parser.add_argument("--batch", action="store_true",
                        help="with --lockstep: stay up and run the manoeuvres ordered as JSON lines on stdin "
                             "(see module doc)")
    parser.add_argument("--cycles", type=argtypes.count, metavar="N", help="stop after this many cycles")
    parser.add_argument("--command-timeout", type=argtypes.number(int, lo=1, hi=1000), default=2, metavar="CYCLES",
                        help="hold the last command this many cycles, then go safe (default 2)")
    parser.add_argument("--mute", metavar="START:COUNT",
                        help="send no sensor frames for COUNT cycles from cycle START (fault injection)")
    parser.add_argument("--out", metavar="DIR", type=argtypes.output_dir,
                        help="write plant_log.npz and plant_summary.json here")
    add_bus_arguments(parser)


def _mute_window(spec: str | None):
    if not spec:
        return None
    try:
        start, count = (int(x) for x in spec.split(":"))
    except ValueError:
        raise SystemExit(f"hil plant run: --mute wants START:COUNT, got {spec!r}") from None
    return lambda cycle: start <= cycle < start + count


def build_node(args) -> PlantNode:
    scenario = get_scenario(args.manoeuvre)
    check_mu_hat((scenario.mu if args.mu is None else args.mu) + args.mu_bias)
    plant = make_plant(scenario, seed=args.seed, mass_kg=args.mass, grip=args.grip)
    node = PlantNode(plant, load_codec(), PlantNodeConfig(command_timeout_cycles=args.command_timeout))
    node.start(scenario=scenario, entry_speed_mps=entry_speed_mps(scenario, args.speed), mu=args.mu,
               mu_est_bias=args.mu_bias, seed=args.seed, noise=not args.no_noise)
    return node


def _summary(args, node: PlantNode, stats, backend: str) -> dict:
    status = node.plant.course_status()
    return {"manoeuvre": args.manoeuvre, "passed": status.passed, "completed": status.completed,
            "cone_strikes": status.cone_strikes, "spun": status.spun, "off_course": status.off_course,
            "max_abs_beta_deg": float(np.degrees(status.max_abs_beta_rad)), "t_s": status.t_s,
            "lockstep": args.lockstep, "backend": backend, "stats": asdict(stats), "rx": node.rx.counters()}


def run(args) -> int:
    if args.batch:
        return run_batch(args)
    try:
        node = build_node(args)
        mute = _mute_window(args.mute)
        handle = open_bus(bus_config_from_args(args, lockstep=args.lockstep, node_name="plant"))
    except (BusError, ValueError) as exc:
        print(f"hil plant run: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    with handle:
        service = PlantService(handle.bus, node, lockstep=args.lockstep, mute=mute)
        stats = service.run(max_cycles=args.cycles, stop=stop)
    summary = _summary(args, node, stats, handle.backend)
    if args.out:
        write_run_files(args.out, "plant", node.log(), summary)
    print(json.dumps(summary))
    return 0


def _drain(bus) -> int:
    n = 0
    while bus.recv(0) is not None:
        n += 1
    return n


def run_batch(args) -> int:
    if not args.lockstep:
        print("hil plant run: --batch needs --lockstep", file=sys.stderr)
        return 2
    order_parser = ArgvParser("run")
    add_run_arguments(order_parser)
    order_parser.add_argument("--out")
    order_parser.add_argument("--command-timeout", type=int, default=2)
    try:
        handle = open_bus(bus_config_from_args(args, lockstep=True, node_name="plant"))
    except (BusError, ValueError) as exc:
        print(f"hil plant run: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()

    def run_order(order: dict) -> dict:
        req = order_parser.parse_args(argv_of(order, "run"))
        req.lockstep = True   # for the summary
        node = build_node(req)
        stale = _drain(handle.bus)
        stats = PlantService(handle.bus, node, lockstep=True).run(stop=stop)
        summary = {**_summary(req, node, stats, handle.backend), "stale_frames_drained": stale}
        if req.out:
            write_run_files(req.out, "plant", node.log(), summary)
        return summary

    with handle:
        print("READY", flush=True)
        serve_orders(run_order, stop=stop)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plant_svc", description="Run the plant emulator service.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


def add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--manoeuvre", default="hdlc", choices=sorted(SCENARIOS), help="default hdlc")
    parser.add_argument("--speed", type=argtypes.kmh, default=90.0, metavar="KMH",
                        help="entry speed in km/h, (0, 250] (default 90)")
    parser.add_argument("--mu", type=_MU, default=0.85, metavar="MU",
                        help=f"road adhesion, [{MU_MIN:g}, {MU_MAX:g}] (default 0.85)")
    parser.add_argument("--seed", type=_SEED, default=0, metavar="S", help="noise seed (default 0)")
    parser.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    parser.add_argument("--autostart", action="store_true", help="start the first run at once")
    parser.add_argument("--no-loop", action="store_true", help="do not restart a finished run after 2 s")
    parser.add_argument("--zenoh-config", metavar="JSON5", help="Zenoh config file (default: loopback port plan)")
    from hil.security import add_exposure_arguments  # why: start-up time

    add_exposure_arguments(parser, what="the Zenoh listen port")
    add_realtime_arguments(parser)
    add_bus_arguments(parser)


def serve(args) -> int:
    """Real time until stopped, with telemetry and run control over Zenoh, and a line on stdout for each finished
    run (hil.core.run_line)."""
    from hil.security import SecurityError, resolve_token, warn_exposed  # why: start-up time
    from hil.telemetry.session import SessionConfigError, beyond_loopback, build_config, open_config  # why: start-up
    from plant_svc.telemetry import PlantTelemetry, RunSettings  # why: start-up time

    try:
        resolve_token(args)  # before anything starts: --expose without a token is refused
    except SecurityError as exc:
        print(f"hil plant serve: {exc}", file=sys.stderr)
        return 2

    settings = RunSettings(manoeuvre=args.manoeuvre, speed_mps=args.speed / 3.6, mu=args.mu, seed=args.seed,
                           noise=not args.no_noise, loop=not args.no_loop)
    try:
        get_scenario(args.manoeuvre)
        node = PlantNode(make_plant_for(settings), load_codec())
        node.start(scenario=get_scenario(args.manoeuvre), entry_speed_mps=settings.speed_mps, mu=settings.mu,
                   seed=settings.seed, noise=settings.noise)
        node.stop()
        handle = open_bus(bus_config_from_args(args, lockstep=False, node_name="plant"))
    except (BusError, ValueError) as exc:
        print(f"hil plant serve: {exc}", file=sys.stderr)
        return 2
    try:
        cfg = build_config("plant", config_file=args.zenoh_config, expose=args.expose,
                           extra_connect=args.zenoh_connect)
        session = open_config(cfg)
    except (SessionConfigError, Exception) as exc:  # zenoh raises its own error type for a taken port
        handle.close()
        print(f"hil plant serve: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 2
    warn_exposed("hil plant serve", [f"Zenoh {ep} (user/password authentication with the token)"
                                     for ep in beyond_loopback(cfg)])
    stop = stop_on_signals()
    printer = _LinePrinter()   # started before the real-time options: it runs at normal priority
    telemetry = PlantTelemetry(session, node, settings, on_run_end=printer.put)
    try:
        _, timing, collector = apply_realtime_arguments(args, "plant")
    except ValueError as exc:
        handle.close()
        session.close()
        print(f"hil plant serve: {exc}", file=sys.stderr)
        return 2
    with handle:
        service = PlantService(handle.bus, node, on_cycle=lambda n: telemetry.on_cycle(n, service.stats),
                               timing=timing, collector=collector)
        telemetry.round_trips_ns = service.round_trips_ns
        telemetry.lateness_ns = service.lateness_ns
        telemetry.skipped_periods = lambda: service.rate.stats.skipped if service.rate is not None else 0
        telemetry.bus = handle.bus
        if args.autostart:
            telemetry.start_run()
        print("READY", flush=True)
        try:
            service.serve(stop=stop, before_cycle=telemetry.apply_pending)
        finally:
            telemetry.close()
            session.close()
            printer.close()
            if timing is not None:
                timing.save(args.timing_out, backend=handle.backend)
    print(json.dumps({"cycles": service.stats.cycles, "runs": telemetry.run_id}))
    return 0


class _LinePrinter:
    """Each finished run's line to stdout (`hil up` echoes it) from a thread of its own: a reader that stops
    reading must not stall the plant's loop in a write. A closed stdout drops the lines (stop_on_signals)."""

    def __init__(self):
        self._lines: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="run-lines", daemon=True)
        self._thread.start()

    def put(self, line: str) -> None:
        self._lines.put(line)

    def _run(self) -> None:
        while (line := self._lines.get()) is not None:
            print(line, flush=True)

    def close(self, timeout_s: float = 1.0) -> None:
        """The lines put so far, printed (unless the reader has stalled for `timeout_s`)."""
        self._lines.put(None)
        self._thread.join(timeout_s)


def make_plant_for(settings):
    from plant_svc.core.plant import Plant  # why: start-up time

    return Plant(scenario=get_scenario(settings.manoeuvre), seed=settings.seed)
