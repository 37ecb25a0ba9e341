"""`hil`: the command line of the HIL system. Every subcommand has --help."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from hil import argtypes as at
from hil import exchange, hub, localbus
from hil.bus import BusError, add_bus_arguments, bus_config_from_args, open_bus


def _cmd_bus_up(args) -> int:
    return localbus.run(args) if args.bus == "local" else hub.run(args)


def _cmd_bus_monitor(args) -> int:
    from hil.contract import load_codec
    from hil.monitor import monitor

    try:
        handle = open_bus(bus_config_from_args(args))
    except (BusError, ValueError) as exc:
        print(f"hil bus monitor: {exc}", file=sys.stderr)
        return 2
    live = sys.stdout.isatty() and not args.once
    duration = args.duration if args.duration is not None else (None if live else 2.0)
    try:
        with handle:
            monitor(handle.bus, load_codec(), duration_s=duration, live=live)
    except KeyboardInterrupt:
        pass
    return 0


def _cmd_bus_load(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from hil.contract import load_codec
    from hil.core.busload import measured_load_pct, message_set_load

    codec = load_codec()
    rows = message_set_load(codec.specs.values(), args.bitrate)
    total_worst = sum(r.load_worst_pct for r in rows)
    total_nominal = sum(r.load_nominal_pct for r in rows)
    if args.json:
        print(json.dumps({"bitrate_bps": args.bitrate, "budget_pct": args.budget,
                          "messages": [r.__dict__ for r in rows],
                          "total_worst_pct": total_worst, "total_nominal_pct": total_nominal}))
    else:
        table = Table(title=f"Worst-case bus load at {args.bitrate / 1000:g} kbit/s (55 + 10·n bits per frame)")
        for col in ("ID", "Message", "DLC", "Cycle ms", "Bits", "Worst %", "Unstuffed %"):
            table.add_column(col, justify="left" if col == "Message" else "right", no_wrap=True)
        for r in rows:
            table.add_row(f"0x{r.frame_id:03X}", r.name, str(r.length), f"{r.cycle_ms:g}", str(r.bits_worst),
                          f"{r.load_worst_pct:.2f}", f"{r.load_nominal_pct:.2f}")
        table.add_section()
        table.add_row("", "TOTAL", "", "", "", f"{total_worst:.2f}", f"{total_nominal:.2f}")
        console = Console()
        console.print(table)
        verdict = "within" if total_worst <= args.budget else "OVER"
        console.print(f"Total worst-case load {total_worst:.2f} % is {verdict} the {args.budget:g} % budget "
                      f"({args.budget - total_worst:.2f} % left for XCP DAQ and events).")
    if args.measure:
        try:
            handle = open_bus(bus_config_from_args(args))
        except (BusError, ValueError) as exc:
            print(f"hil bus load: {exc}", file=sys.stderr)
            return 2
        from controller_svc.xcp import XCP_CMD_ID, XCP_RES_ID

        # The contract's cyclic frames, XCP's two IDs (responses and DAQ on 0x7E1, commands on 0x7E0) and the
        # rest, counted apart: each as its share of the bus at worst-case frame length.
        contract_ids = {r.frame_id for r in rows}
        classes = {"contract": [], "xcp_res_daq": [], "xcp_cmd": [], "other": []}
        with handle:
            end = time.monotonic() + args.measure
            while (left := end - time.monotonic()) > 0:
                msg = handle.bus.recv(min(left, 0.1))
                if msg is None:
                    continue
                fid = msg.arbitration_id
                key = ("contract" if fid in contract_ids and not msg.is_extended_id else
                       "xcp_res_daq" if fid == XCP_RES_ID and not msg.is_extended_id else
                       "xcp_cmd" if fid == XCP_CMD_ID and not msg.is_extended_id else "other")
                classes[key].append(msg.dlc)
        lengths = [n for v in classes.values() for n in v]
        measured = {"duration_s": args.measure, "frames": len(lengths),
                    "load_worst_pct": measured_load_pct(lengths, args.measure, args.bitrate),
                    "contract_computed_pct": total_worst,
                    **{k: {"frames": len(v), "load_worst_pct": measured_load_pct(v, args.measure, args.bitrate)}
                       for k, v in classes.items()}}
        if args.json:
            print(json.dumps({"measured": measured}))
        else:
            print(f"Measured over {args.measure:g} s: {len(lengths)} frames, worst-case load "
                  f"{measured['load_worst_pct']:.2f} %")
            for key, label in (("contract", "contract frames"),
                               ("xcp_res_daq", f"XCP_RES/DAQ 0x{XCP_RES_ID:03X}"),
                               ("xcp_cmd", f"XCP_CMD 0x{XCP_CMD_ID:03X}"), ("other", "other frames")):
                extra = f" (contract computed {total_worst:.2f} %)" if key == "contract" else ""
                print(f"  {label:18s} {measured[key]['frames']:7d} frames {measured[key]['load_worst_pct']:7.2f} %"
                      f"{extra}")
    return 0 if total_worst <= args.budget else 3


def _cmd_bus_dump(args) -> int:
    try:
        handle = open_bus(bus_config_from_args(args))
    except (BusError, ValueError) as exc:
        print(f"hil bus dump: {exc}", file=sys.stderr)
        return 2
    from hil.proc import stop_on_signals

    name = "hub0" if handle.backend == "hub" else args.channel if "/" not in args.channel else "local0"
    end = None if args.duration is None else time.monotonic() + args.duration
    count = 0
    out = sys.stdout
    stop = stop_on_signals()  # SIGTERM and SIGHUP end the loop like Ctrl-C: what was received is written out
    try:
        with handle:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                msg = handle.bus.recv(0.1)
                if msg is None:
                    continue
                out.write(format_candump(msg, name))
                count += 1
                if args.count and count >= args.count:
                    break
    except KeyboardInterrupt:
        pass
    except BrokenPipeError:
        return 0
    finally:
        stop.restore()
    out.flush()
    print(f"hil bus dump: {count} frames", file=sys.stderr)  # what was written: a log's reader can check it
    return 0


def format_candump(msg, interface: str) -> str:
    """One frame in candump's -L log format: `(seconds.micros) iface ID#DATA`."""
    ts = msg.timestamp or time.time()
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    body = "R" if msg.is_remote_frame else msg.data.hex().upper()
    return f"({ts:.6f}) {interface} {ident}#{body}\n"


def _cmd_exchange(args) -> int:
    return exchange.run(args)


def _cmd_up(args) -> int:
    from hil_cli import stack

    return stack.run(args)


def _plant_app():
    from plant_svc import app

    return app


def _controller_app():
    from controller_svc import app

    return app


def _report_app():
    from evaluation import report_cli

    return report_cli


def _run_app():
    from evaluation import run_cli

    return run_cli


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hil4ws")
    except PackageNotFoundError:
        return "(not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hil", description="Real-time HIL system for 4WS-4WD vehicles.")
    parser.add_argument("--version", action="version", version=f"hil {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    up = sub.add_parser("up", help="start the whole stack and run the main job",
                        description="Start the bus (vcan0 if present, else the loopback hub), the controller, the "
                                    "plant and the dashboard, and run the default HDLC (90 km/h, mu 0.85, "
                                    "proposed) at once and in a loop. Ctrl-C stops everything.")
    from hil_cli import stack

    stack.add_arguments(up)
    up.set_defaults(func=_cmd_up)

    bus = sub.add_parser("bus", help="the CAN bus: hub, monitor, load, dump",
                         description="Work with the CAN bus.")
    bsub = bus.add_subparsers(dest="bus_command", required=True, metavar="SUBCOMMAND")

    b_up = bsub.add_parser("up", help="run the loopback CAN hub or the local bus broker in the foreground",
                           description="Run a bus broker: the loopback CAN hub (python-can-remote over a virtual "
                                       "bus, TCP on 127.0.0.1) or the local bus (SocketCAN frame records over a "
                                       "Unix-domain socket, the fast path for lockstep).")
    b_up.add_argument("--bus", default="hub", choices=["hub", "local"], help="which broker (default hub)")
    hub.add_arguments(b_up)
    localbus.add_arguments(b_up)
    b_up.set_defaults(func=_cmd_bus_up)

    b_mon = bsub.add_parser("monitor", help="live table of frames, rates, signals and E2E errors",
                            description="Show a live table of the frames on the bus (like cantools monitor).")
    b_mon.add_argument("--duration", type=at.seconds, metavar="S", help="stop after this many seconds")
    b_mon.add_argument("--once", action="store_true", help="collect for --duration (default 2 s), print once")
    add_bus_arguments(b_mon)
    b_mon.set_defaults(func=_cmd_bus_monitor)

    b_load = bsub.add_parser("load", help="worst-case bus load of the contract at 500 kbit/s",
                             description="Compute the worst-case bus load of the DBC's cyclic message set.")
    b_load.add_argument("--bitrate", type=at.number(int, lo=10_000, hi=1_000_000, unit="bit/s"), default=500_000,
                        metavar="BPS", help="bit rate of classic CAN in bit/s, 10000..1000000 (default 500000)")
    b_load.add_argument("--budget", type=at.percent, default=35.0, metavar="PCT",
                        help="budget in percent (default 35); exit code 3 when the total exceeds it")
    b_load.add_argument("--json", action="store_true", help="print JSON instead of a table")
    b_load.add_argument("--measure", type=at.seconds, metavar="S", help="also measure the bus for S seconds")
    add_bus_arguments(b_load)
    b_load.set_defaults(func=_cmd_bus_load)

    b_dump = bsub.add_parser("dump", help="print frames in candump -L format",
                             description="Print received frames in candump's -L log format.")
    b_dump.add_argument("--duration", type=at.seconds, metavar="S", help="stop after this many seconds")
    b_dump.add_argument("--count", type=at.count, metavar="N", help="stop after this many frames")
    add_bus_arguments(b_dump)
    b_dump.set_defaults(func=_cmd_bus_dump)

    plant = sub.add_parser("plant", help="the plant emulator service", description="The plant emulator service.")
    psub = plant.add_subparsers(dest="plant_command", required=True, metavar="SUBCOMMAND")
    p_run = psub.add_parser("run", help="run one manoeuvre as the plant on the bus",
                            description="Run the plant emulator on the bus for one manoeuvre (reset, run, report).")
    _plant_app().add_arguments(p_run)
    p_run.set_defaults(func=lambda a: _plant_app().run(a))

    p_serve = psub.add_parser("serve", help="run the plant in real time with telemetry and run control",
                              description="Run the plant service in real time until stopped, publishing "
                                          "telemetry and taking run requests over Zenoh.")
    _plant_app().add_serve_arguments(p_serve)
    p_serve.set_defaults(func=lambda a: _plant_app().serve(a))

    ctrl = sub.add_parser("controller", help="the controller service", description="The controller service.")
    csub = ctrl.add_subparsers(dest="controller_command", required=True, metavar="SUBCOMMAND")
    c_run = csub.add_parser("run", help="run the controller on the bus",
                            description="Run the controller service on the bus until stopped.")
    _controller_app().add_arguments(c_run)
    c_run.set_defaults(func=lambda a: _controller_app().run(a))

    run = sub.add_parser("run", help="run one manoeuvre over the service pair (or in-process)",
                         description="Run one manoeuvre closed-loop: controller and plant processes on the bus "
                                     "(lockstep by default), or --in-process over the same codec.")
    _run_app().add_arguments(run)
    run.set_defaults(func=lambda a: _run_app().run(a))

    rep = sub.add_parser("report", help="reproduce the paper's evaluation (Tables 7-9, figures, sweeps)",
                         description="Reproduce the paper's evaluation on this plant: Tables 7-9 beside the "
                                     "paper's, Figs. 11-13-style time series, radar charts and sweep heat maps, "
                                     "written as markdown + PNG.")
    _report_app().add_report_arguments(rep)
    rep.set_defaults(func=lambda a: _report_app().run(a))

    sw = sub.add_parser("sweep", help="parameter sweeps as heat maps (PNG + CSV)",
                        description="Run parameter sweeps (Figs. 4, 7, 10, 14) and write heat maps.")
    _report_app().add_sweep_arguments(sw)
    sw.set_defaults(func=lambda a: _report_app().run(a))

    from evaluation import tune_cli

    tn = sub.add_parser("tune", help="optimise a strategy's parameters (PSO, CMA, DE) against Table 5 and speed",
                        description="Optimise a strategy's controller parameters from the parameter store (PSO as "
                                    "the paper's [38], CMA-ES or DE via nevergrad) against the Table 5 indices and "
                                    "the passing speed over manoeuvres and seeds; a resumable study folder with the "
                                    "best set as a parameter file (JSON + DCM), a convergence plot and a summary.",
                        epilog=tune_cli.__doc__.split("\n\n", 1)[1],
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    tune_cli.add_arguments(tn)
    tn.set_defaults(func=tune_cli.run)

    from hil.recording import recorder

    rec = sub.add_parser("record", help="record the bus and the telemetry to MCAP (like CANape's recorder)",
                         description="Record every frame, the decoded signals, the telemetry, the calibration log "
                                     "and markers to crash-safe MCAP files, as its own process on the bus and the "
                                     "Zenoh mesh. Start/stop/marker also from the dashboard's Record panel.")
    recorder.add_arguments(rec)
    rec.set_defaults(func=recorder.run)

    from hil.recording import tools as mcap_tools

    mc = sub.add_parser("mcap", help="inspect and recover recordings: info, cat, recover",
                        description="Work with MCAP session recordings.")
    mcap_tools.add_parsers(mc.add_subparsers(dest="mcap_command", required=True, metavar="SUBCOMMAND"))

    from hil.recording import export

    exp = sub.add_parser("export", help="export a recording: candump, asc, blf, csv, parquet, mf4",
                         description="Export a recording's raw frames through python-can's writers (candump -L, "
                                     "ASC, BLF, MF4) or its decoded signals as a table (CSV, Parquet; one column "
                                     "per signal, time in s).")
    export.add_arguments(exp)
    exp.set_defaults(func=export.run)

    from hil_cli import replay

    rp = sub.add_parser("replay", help="replay a recording to the dashboard, the bus or the controller",
                        description=replay.__doc__.split("\n\n")[0])
    replay.add_arguments(rp)
    rp.set_defaults(func=replay.run)

    from hil_cli import bench

    bn = sub.add_parser("bench", help="timing suites: cycle jitter and end-to-end latency against cyclictest",
                        description=bench.__doc__.split("\n\n")[0])
    bench.add_parsers(bn.add_subparsers(dest="bench_command", required=True, metavar="SUBCOMMAND"))

    ex = sub.add_parser("exchange", help="speak the contract as the plant or the controller (transport check)",
                        description=exchange.__doc__.splitlines()[0])
    exchange.add_arguments(ex)
    ex.set_defaults(func=_cmd_exchange)

    import argparse as _ap

    from hil.faults import proxy as fault_proxy

    inj = sub.add_parser("inject", help="a fault-injecting proxy in front of one service (drop, delay, CRC, ...)",
                         description=fault_proxy.__doc__.split("\n\n")[0], epilog=fault_proxy.epilog(),
                         formatter_class=_ap.RawDescriptionHelpFormatter)
    fault_proxy.add_arguments(inj)
    inj.set_defaults(func=fault_proxy.run)

    from hil_cli import campaign

    camp = sub.add_parser("campaign", help="run every fault against the live stack and tabulate the reactions",
                          description=campaign.__doc__.split("\n\n")[0])
    campaign.add_arguments(camp)
    camp.set_defaults(func=campaign.run)

    from controller_svc.xcp import cli as xcp_cli  # `hil a2l`, `hil dcm` (issue 13)

    xcp_cli.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # `hil bench --load browser` re-runs itself
    try:
        return args.func(args)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # the last line of defence (issue 14): no traceback reaches a user
        if os.environ.get("HIL_DEBUG") == "1":
            raise
        print(f"hil {args.command}: unexpected {type(exc).__name__}: {exc} (HIL_DEBUG=1 shows the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
