"""`hil controller run`: run the controller service on the bus.

With `--batch` (lockstep only) the process stays up across runs, as a controller PC on a HIL bench does, and
takes its orders as JSON lines on standard input, answering each with one JSON line on standard output:

- `{"id": ID, "arm": [ARGS...]}`: a fresh controller (strategy, parameters, monitor, log) from the same
  `--strategy/--param/--params-file` arguments as the command line, answering the next cycle; reply
  `{"id": ID, "armed": true}`;
- `{"id": ID, "end": DIR}`: write the run's controller_log.npz and controller_summary.json to DIR; reply
  `{"id": ID, "saved": DIR, ...summary}`.

A request that cannot be carried out gets `{"id": ID, "error": "..."}` and changes nothing. End of input
stops the service.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from dataclasses import asdict

from controller_svc.core.controller import Controller
from controller_svc.core.strategies import strategy_class
from controller_svc.node import COMPUTE_BUDGET_US, ControllerNode, CycleLog
from controller_svc.options import STRATEGIES, add_arguments, add_config_arguments  # noqa: F401 (re-exported)
from controller_svc.params.store import ParameterStore
from controller_svc.service import ControllerService
from controller_svc.xcp.endpoint import xcp_from_args
from hil.bus import BusError, bus_config_from_args, open_bus
from hil.contract import load_codec
from hil.orders import ArgvParser, argv_of, serve_orders
from hil.proc import stop_on_signals
from hil.run_files import write_run_files
from hil.security import SecurityError, resolve_token, warn_exposed
from hil.timing import apply_realtime_arguments


def build_store(args) -> ParameterStore:
    store = ParameterStore()
    if args.params_file:
        store.load_json(args.params_file)
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--param wants NAME=VALUE, got {item!r}")
        spec = store.spec(name.strip())
        store.stage(spec.name, int(value) if spec.type == "int" else float(value), source="cli", op="startup")
    result = store.commit()
    if result.error:
        raise ValueError(result.error)
    return store


def build_node(args, codec) -> ControllerNode:
    """A controller with its parameter store, from --strategy/--param/--params-file."""
    strategy_class(args.strategy)
    store = build_store(args)
    return ControllerNode(Controller(store.snapshot(), args.strategy), codec, store)


def run(args) -> int:
    try:
        resolve_token(args)  # before anything starts: --expose without a token is refused
    except SecurityError as exc:
        print(f"hil controller run: {exc}", file=sys.stderr)
        return 2
    if args.batch:
        return run_batch(args)
    try:
        node = build_node(args, load_codec())
        xcp = xcp_from_args(args, node.codec)
        handle = open_bus(bus_config_from_args(args, lockstep=args.lockstep, node_name="controller"))
    except (BusError, ValueError, KeyError) as exc:
        print(f"hil controller run: {exc}", file=sys.stderr)
        return 2
    log = CycleLog()
    stop = stop_on_signals()
    telemetry = session = None
    if args.telemetry:
        from controller_svc.telemetry import ControllerTelemetry  # why: zenoh (~0.03 s) only with --telemetry
        from hil.telemetry.session import beyond_loopback, build_config, open_config  # why: as above

        try:
            cfg = build_config("controller", config_file=args.zenoh_config, expose=args.expose,
                               extra_connect=args.zenoh_connect)
            session = open_config(cfg)
        except Exception as exc:  # zenoh raises its own error type for a taken port
            handle.close()
            print(f"hil controller run: cannot open the Zenoh session: {exc}", file=sys.stderr)
            return 2
        warn_exposed("hil controller run", [f"Zenoh {ep} (user/password authentication with the token)"
                                            for ep in beyond_loopback(cfg)])
        telemetry = ControllerTelemetry(session, node, param_dir=args.param_dir)
        telemetry.bus = handle.bus
        if xcp is not None:
            xcp.on_calibration = telemetry.on_calibration   # XCP's reference-page copies reach the log too

    def on_cycle(n):
        if args.out:
            log.add(n.last)
        if telemetry is not None:
            telemetry.on_cycle(n, service.stats)

    timing = collector = None
    if not args.lockstep:
        node.compute_budget_us = COMPUTE_BUDGET_US
        try:
            _, timing, collector = apply_realtime_arguments(args, "controller")
        except ValueError as exc:
            handle.close()
            print(f"hil controller run: {exc}", file=sys.stderr)
            return 2
    print("READY", flush=True)
    with handle:
        service = ControllerService(handle.bus, node, lockstep=args.lockstep, deadline_ms=args.deadline_ms,
                                    xcp=xcp,
                                    on_cycle=on_cycle, timing=timing, collector=collector)
        try:
            stats = service.run(stop=stop, idle_timeout_s=args.idle_timeout, max_cycles=args.cycles)
        finally:
            if telemetry is not None:
                telemetry.close()
                session.close()
            if timing is not None:
                timing.save(args.timing_out, backend=handle.backend)
    summary = {"strategy": args.strategy, "backend": handle.backend, "param_version": node.param_version,
               "degraded_cycles": node.degraded_cycles, "stats": asdict(stats), "rx": node.rx.counters()}
    if args.out:
        write_run_files(args.out, "controller", log.arrays(), summary)
    print(json.dumps(summary))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m controller_svc", description="Run the controller service.")
    add_arguments(parser)
    return run(parser.parse_args(argv))


class _BatchRun:
    """The controller of the current batch run and its log."""

    def __init__(self, node: ControllerNode, strategy: str):
        self.request_parser = ArgvParser("arm")
        add_config_arguments(self.request_parser)
        self.codec = node.codec
        self.arm(node, strategy)

    def build(self, argv: list[str]) -> tuple[ControllerNode, str]:
        req = self.request_parser.parse_args(argv)
        return build_node(req, self.codec), req.strategy

    def arm(self, node: ControllerNode, strategy: str) -> None:
        self.node, self.log, self.strategy = node, CycleLog(), strategy

    def summary(self, backend: str) -> dict:
        node = self.node
        return {"strategy": self.strategy, "backend": backend, "param_version": node.param_version,
                "degraded_cycles": node.degraded_cycles, "cycles": node.cycles}


def _serve_batch_orders(service: ControllerService, batch: _BatchRun, backend: str, stop) -> None:
    def handle(order: dict) -> dict:
        if "arm" in order:
            node, strategy = batch.build(argv_of(order, "arm"))
            with service.lock:  # between two cycles: the next one is the fresh controller's first
                service.node = node
                batch.arm(node, strategy)
            return {"armed": True}
        if "end" in order:
            with service.lock:  # the run's last cycle is logged before this writes
                summary = batch.summary(backend)
                write_run_files(order["end"], "controller", batch.log.arrays(), summary)
            return {"saved": order["end"], **summary}
        raise ValueError("an order has 'arm' or 'end'")

    serve_orders(handle)
    stop.set()  # end of input ends the service


def run_batch(args) -> int:
    if not args.lockstep:
        print("hil controller run: --batch needs --lockstep", file=sys.stderr)
        return 2
    try:
        batch = _BatchRun(build_node(args, load_codec()), args.strategy)
        xcp = xcp_from_args(args, batch.codec)
        handle = open_bus(bus_config_from_args(args, lockstep=True, node_name="controller"))
    except (BusError, ValueError, KeyError) as exc:
        print(f"hil controller run: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    with handle:
        service = ControllerService(handle.bus, batch.node, lockstep=True, on_cycle=lambda n: batch.log.add(n.last),
                                    xcp=xcp)
        orders = threading.Thread(target=_serve_batch_orders, args=(service, batch, handle.backend, stop),
                                  name="batch-orders", daemon=True)
        print("READY", flush=True)
        orders.start()
        service.run(stop=stop)
    return 0
