"""`hil bus up | monitor | load | ctl | dump`: the CAN bus (hil.hub, hil.localbus, hil.busctl, hil.monitor,
hil.core.busload)."""

from __future__ import annotations

import json
import sys
import time

HELP = "the CAN bus: hub, monitor, load, dump, the local broker's control socket"


def add_subparser(subparsers) -> None:
    # why: start-up time (only this command's parser needs them)
    from hil import argtypes as at  # why: start-up time
    from hil import hub, localbus  # why: start-up time
    from hil.bus import BITRATE_REALTIME_BPS, add_bus_arguments  # why: start-up time

    bus = subparsers.add_parser("bus", help=HELP, description="Work with the CAN bus.")
    sub = bus.add_subparsers(dest="bus_command", required=True, metavar="SUBCOMMAND")

    b_up = sub.add_parser("up", help="run the loopback CAN hub or the local bus broker in the foreground",
                          description="Run a bus broker: the loopback CAN hub (python-can-remote over a virtual "
                                      "bus, TCP on 127.0.0.1) or the local bus (SocketCAN frame records over a "
                                      "Unix-domain socket, the fast path for lockstep).")
    b_up.add_argument("--bus", default="hub", choices=["hub", "local"], help="which broker (default hub)")
    hub.add_arguments(b_up)
    localbus.add_arguments(b_up, bitrate_default=BITRATE_REALTIME_BPS)
    b_up.set_defaults(func=run_up)

    b_mon = sub.add_parser("monitor", help="live table of frames, rates, signals and E2E errors",
                           description="Show a live table of the frames on the bus (like cantools monitor).")
    b_mon.add_argument("--duration", type=at.seconds, metavar="S", help="stop after this many seconds")
    b_mon.add_argument("--once", action="store_true", help="collect for --duration (default 2 s), print once")
    add_bus_arguments(b_mon)
    b_mon.set_defaults(func=run_monitor)

    b_load = sub.add_parser("load", help="worst-case bus load of the contract at 500 kbit/s",
                            description="Compute the worst-case bus load of the DBC's cyclic message set.")
    b_load.add_argument("--bitrate", type=at.number(int, lo=10_000, hi=1_000_000, unit="bit/s"), default=500_000,
                        metavar="BPS", help="bit rate of classic CAN in bit/s, 10000..1000000 (default 500000)")
    b_load.add_argument("--budget", type=at.percent, default=35.0, metavar="PCT",
                        help="budget in percent (default 35); exit code 3 when the total exceeds it")
    b_load.add_argument("--json", action="store_true", help="print JSON instead of a table")
    b_load.add_argument("--measure", type=at.seconds, metavar="S",
                        help="also measure the bus for S seconds: on a timed local bus from the bits its broker sent "
                             "(stuffing, retransmissions and error frames as they were), elsewhere from the frames "
                             "seen at worst-case length")
    add_bus_arguments(b_load, bitrate=False)
    b_load.set_defaults(func=run_load)

    b_ctl = sub.add_parser("ctl", help="ask a local bus broker: nodes, stats, faults, restarts",
                           description="Send one request to a local bus broker's control socket and print its JSON "
                                       "answer (hil.busctl lists the ops). Values are JSON where they parse as JSON, "
                                       "else text: `hil bus ctl fault kind=corrupt ids='[\"STEER_CMD\"]' count=3`, "
                                       "`hil bus ctl restart node=plant`, `hil bus ctl stats window_ms=500`, "
                                       "`hil bus ctl trace start=true`, later `hil bus ctl trace stop=true` (each "
                                       "frame's queue, start and end times). Exit 2 when the broker refuses (nothing "
                                       "changed).")
    b_ctl.add_argument("op", choices=["info", "nodes", "stats", "trace", "fault", "restart"], help="the request")
    b_ctl.add_argument("args", nargs="*", metavar="KEY=VALUE", help="its arguments")
    b_ctl.add_argument("--channel", default="vcan0", type=at.channel_name,
                       help="local bus name or socket path (default vcan0)")
    b_ctl.set_defaults(func=run_ctl)

    b_dump = sub.add_parser("dump", help="print frames in candump -L format",
                            description="Print received frames in candump's -L log format.")
    b_dump.add_argument("--duration", type=at.seconds, metavar="S", help="stop after this many seconds")
    b_dump.add_argument("--count", type=at.count, metavar="N", help="stop after this many frames")
    add_bus_arguments(b_dump)
    b_dump.set_defaults(func=run_dump)


def run_up(args) -> int:
    from hil import hub, localbus  # why: start-up time

    return localbus.run(args) if args.bus == "local" else hub.run(args)


def run_monitor(args) -> int:
    # why: start-up time
    from hil.bus import BusError, bus_config_from_args, open_bus  # why: start-up time
    from hil.contract import load_codec  # why: start-up time
    from hil.monitor import monitor  # why: start-up time

    try:
        handle = open_bus(bus_config_from_args(args, node_name="monitor"))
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


def run_load(args) -> int:
    from hil.contract import load_codec  # why: start-up time
    from hil.core.busload import message_set_load  # why: start-up time

    rows = message_set_load(load_codec().specs.values(), args.bitrate)
    total_worst = sum(r.load_worst_pct for r in rows)
    total_nominal = sum(r.load_nominal_pct for r in rows)
    if args.json:
        print(json.dumps({"bitrate_bps": args.bitrate, "budget_pct": args.budget,
                          "messages": [r.__dict__ for r in rows],
                          "total_worst_pct": total_worst, "total_nominal_pct": total_nominal}))
    else:
        _print_load_table(args, rows, total_worst, total_nominal)
    if args.measure:
        status = _measure_load(args, rows, total_worst)
        if status:
            return status
    return 0 if total_worst <= args.budget else 3


def _print_load_table(args, rows, total_worst: float, total_nominal: float) -> None:
    # why: start-up time
    from rich.console import Console  # why: start-up time
    from rich.table import Table  # why: start-up time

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


def _measure_load(args, rows, total_worst: float) -> int:
    """`--measure S`: the frames seen in S seconds, by class, as their share of the bus; 2 when no bus opens."""
    # why: start-up time
    from controller_svc.xcp import XCP_CMD_ID, XCP_RES_ID  # why: start-up time
    from hil.bus import BusError, bus_config_from_args, open_bus  # why: start-up time
    from hil.core.busload import measured_load_pct  # why: start-up time

    try:
        handle = open_bus(bus_config_from_args(args, node_name="load"))
    except (BusError, ValueError) as exc:
        print(f"hil bus load: {exc}", file=sys.stderr)
        return 2
    # The contract's cyclic frames, XCP's two IDs (responses and DAQ on 0x7E1, commands on 0x7E0) and the
    # rest, counted apart: each as its share of the bus at worst-case frame length.
    contract_ids = {r.frame_id for r in rows}

    def class_of(fid: int, extended: bool) -> str:
        return ("other" if extended else "contract" if fid in contract_ids else "xcp_res_daq" if fid == XCP_RES_ID
                else "xcp_cmd" if fid == XCP_CMD_ID else "other")

    classes = {"contract": [], "xcp_res_daq": [], "xcp_cmd": [], "other": []}
    # A timed local bus counts the bits it sends: those, not worst-case lengths.
    wire = handle.backend == "local" and bool(getattr(handle.bus, "bitrate", 0))
    with handle:
        before = _broker_stats(args.channel) if wire else None
        print(f"hil bus load: measuring for {args.measure:g} s", file=sys.stderr, flush=True)   # the window opens
        end = time.monotonic() + args.measure
        while (left := end - time.monotonic()) > 0:
            msg = handle.bus.recv(min(left, 0.1))
            if msg is not None and not msg.is_error_frame:
                classes[class_of(msg.arbitration_id, msg.is_extended_id)].append(msg.dlc)
        after = _broker_stats(args.channel) if wire else None
    if wire and (before is None or after is None):
        print(f"hil bus load: the broker of {args.channel} did not answer for its statistics", file=sys.stderr)
        return 2
    if wire:
        measured = _wire_load(before, after, class_of, total_worst)
        _print_measured(args, measured, "wire", total_worst)
        return 0
    lengths = [n for v in classes.values() for n in v]
    measured = {"source": "frames", "duration_s": args.measure, "frames": len(lengths),
                "load_worst_pct": measured_load_pct(lengths, args.measure, args.bitrate),
                "contract_computed_pct": total_worst,
                **{k: {"frames": len(v), "load_worst_pct": measured_load_pct(v, args.measure, args.bitrate)}
                   for k, v in classes.items()}}
    _print_measured(args, measured, "load_worst_pct", total_worst)
    return 0


def _broker_stats(channel: str) -> dict | None:
    from hil import busctl  # why: start-up time

    try:
        return busctl.stats(channel)
    except busctl.BusCtlError:
        return None


def _wire_load(before: dict, after: dict, class_of, total_worst: float) -> dict:
    """The load between two of the broker's statistics, by class: bits sent over the bits the window holds."""
    span_ns = after["t_ns"] - before["t_ns"]
    capacity = after["bitrate_bps"] * span_ns / 1e9 or 1.0
    out = {k: {"frames": 0, "bits": 0} for k in ("contract", "xcp_res_daq", "xcp_cmd", "other")}
    for key, bits in after["bits_by_id"].items():
        can_id = int(key, 16)
        row = out[class_of(can_id & 0x1FFF_FFFF, bool(can_id & 0x8000_0000))]
        row["bits"] += bits - before["bits_by_id"].get(key, 0)
        row["frames"] += after["frames_by_id"][key] - before["frames_by_id"].get(key, 0)
    for row in out.values():
        row["load_pct"] = 100.0 * row["bits"] / capacity
    bits = after["bits_sent"] - before["bits_sent"]
    return {"source": "wire", "duration_s": span_ns / 1e9, "bitrate_bps": after["bitrate_bps"],
            "frames": after["frames_sent"] - before["frames_sent"], "bits": bits, "load_pct": 100.0 * bits / capacity,
            "busy_pct": 100.0 * (after["busy_ns"] - before["busy_ns"]) / (span_ns or 1),
            "error_frames": after["error_frames"] - before["error_frames"], "contract_computed_pct": total_worst,
            **out}


def _print_measured(args, measured: dict, key: str, total_worst: float) -> None:
    from controller_svc.xcp import XCP_CMD_ID, XCP_RES_ID  # why: start-up time

    if args.json:
        print(json.dumps({"measured": measured}))
        return
    if key == "wire":
        key = "load_pct"
        print(f"Measured on the wire over {measured['duration_s']:g} s: {measured['frames']} frames, "
              f"{measured['bits']} bits, load {measured['load_pct']:.2f} % (busy {measured['busy_pct']:.2f} %, "
              f"{measured['error_frames']} error frames)")
    else:
        print(f"Measured over {args.measure:g} s: {measured['frames']} frames, worst-case load "
              f"{measured['load_worst_pct']:.2f} %")
    for cls, label in (("contract", "contract frames"), ("xcp_res_daq", f"XCP_RES/DAQ 0x{XCP_RES_ID:03X}"),
                       ("xcp_cmd", f"XCP_CMD 0x{XCP_CMD_ID:03X}"), ("other", "other frames")):
        extra = f" (contract computed {total_worst:.2f} %)" if cls == "contract" else ""
        print(f"  {label:18s} {measured[cls]['frames']:7d} frames {measured[cls][key]:7.2f} %{extra}")


def run_ctl(args) -> int:
    from hil import busctl  # why: start-up time

    request = {}
    for item in args.args:
        key, sep, value = item.partition("=")
        if not sep or not key:
            print(f"hil bus ctl: {item!r} is not KEY=VALUE", file=sys.stderr)
            return 2
        try:
            request[key] = json.loads(value)
        except json.JSONDecodeError:
            request[key] = value
    try:
        reply = busctl.request(args.channel, args.op, **request)
    except busctl.BusCtlError as exc:
        print(f"hil bus ctl: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(reply, indent=1))
    return 0


def run_dump(args) -> int:
    from hil.bus import BusError, bus_config_from_args, open_bus  # why: start-up time

    try:
        handle = open_bus(bus_config_from_args(args, node_name="dump"))
    except (BusError, ValueError) as exc:
        print(f"hil bus dump: {exc}", file=sys.stderr)
        return 2
    from hil.proc import stop_on_signals  # why: start-up time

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
    if msg.is_error_frame:   # as can-utils writes one: the whole can_id, CAN_ERR_FLAG (0x20000000) included
        ident = f"{0x2000_0000 | msg.arbitration_id:08X}"
    else:
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    body = "R" if msg.is_remote_frame else msg.data.hex().upper()
    return f"({ts:.6f}) {interface} {ident}#{body}\n"
