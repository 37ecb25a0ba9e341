"""`hil replay FILE`: a recording back to the dashboard (`--to dashboard`), onto a bus (`--to bus`, like
canplayer), through today's controller for regression (`--to controller`), or closed loop again
(`--resimulate`).

`--to controller` feeds the recorded sensor frames through a fresh controller core with the recorded
parameter set, applies the recorded calibration changes at their cycles, and diffs its commands against the
recorded ones per signal (exit 0: none beyond tolerance; 1: a difference). `--resimulate` runs the recorded
run's manoeuvre, speed, mu and seed again in lockstep, optionally with other parameters or another strategy,
and compares both runs' metrics and time series (PNG).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil import argtypes
from hil.bus import add_bus_arguments


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < v <= 1000:
        raise argparse.ArgumentTypeError(f"speed {v:g} not in (0, 1000]")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="MCAP recording")
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--to", choices=["dashboard", "bus", "controller"], help="where the recording goes")
    mode.add_argument("--resimulate", action="store_true",
                      help="run the recorded manoeuvre again closed loop (lockstep) and compare")
    parser.add_argument("--speed", type=_speed, default=1.0, metavar="X",
                        help="dashboard/bus: replay at X times real time (default 1)")
    parser.add_argument("--loop", action="store_true", help="dashboard/bus: start again at the end")
    parser.add_argument("--paused", action="store_true", help="dashboard: start paused (Play on the timeline)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="controller/resimulate: override a parameter (repeatable)")
    parser.add_argument("--params-file", metavar="JSON", type=argtypes.input_file,
                        help="controller/resimulate: a parameter set to use instead")
    parser.add_argument("--strategy", choices=["proposed", "dyn", "mpc", "passive"],
                        help="controller/resimulate: another strategy than the recorded one")
    parser.add_argument("--run", type=argtypes.number(int, lo=0, hi=10**9), metavar="N",
                        help="resimulate: which recorded run (default the first)")
    parser.add_argument("--report", metavar="DIR", type=argtypes.output_dir,
                        help="controller/resimulate: write the report (JSON, PNG) here")
    parser.add_argument("--serial", action="store_true",
                        help="controller: run the controller in this process (default: in a second process beside "
                             "the decoding and comparing, on recordings of 3 s and more, when there are two cores)")
    parser.add_argument("--zenoh-config", metavar="JSON5", help="dashboard: Zenoh config (default: loopback plan)")
    add_bus_arguments(parser)


def run(args) -> int:
    if not Path(args.file).is_file():
        print(f"hil replay: no such file: {args.file}", file=sys.stderr)
        return 2
    if args.resimulate or args.to == "controller":
        return _replay_here(args)
    if args.to == "bus":
        return _to_bus(args)
    return _to_dashboard(args)


def _replay_here(args) -> int:
    """``--to controller`` and ``--resimulate``: exit 0 (the same), 1 (a difference) or 2 (refused)."""
    # why: start-up time (the controller loads only for these two modes)
    from controller_svc.params.store import ParameterError  # why: start-up time
    from evaluation.replay import ReplayError, load_session  # why: start-up time
    from hil.recording.reader import RecordingReadError  # why: start-up time

    report_dir = Path(args.report) if args.report else None
    try:
        overrides = _overrides(args.param)
        if report_dir is not None:
            report_dir.mkdir(parents=True, exist_ok=True)
        session = load_session(args.file, with_states=args.resimulate)
        if args.resimulate:
            return _resimulate(args, session, overrides, report_dir)
        return _to_controller(args, session, overrides, report_dir)
    except (ReplayError, RecordingReadError, ParameterError) as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"hil replay: {exc.strerror or exc}: {exc.filename or ''}", file=sys.stderr)
        return 2


def _overrides(items: list[str]) -> dict[str, float | int]:
    """``--param NAME=VALUE`` items as typed values, each checked by the parameter store."""
    # why: start-up time
    from controller_svc.params.store import ParameterStore  # why: start-up time
    from evaluation.replay import ReplayError  # why: start-up time

    store = ParameterStore()
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ReplayError(f"--param wants NAME=VALUE, got {item!r}")
        spec = store.spec(name.strip())
        try:
            out[spec.name] = int(value) if spec.type == "int" else float(value)
        except ValueError:
            raise ReplayError(f"--param {item!r}: {value!r} is not a number") from None
        store.stage(spec.name, out[spec.name])
    return out


def _to_controller(args, session, overrides: dict, report_dir: Path | None) -> int:
    from evaluation.replay import plot_controller, print_controller_report, replay_controller  # why: start-up time

    rep = replay_controller(session, file=args.file, strategy=args.strategy, overrides=overrides,
                            params_file=args.params_file, parallel=False if args.serial else None)
    print_controller_report(rep)
    if report_dir is not None:
        (report_dir / "replay_controller.json").write_text(json.dumps(rep.as_dict(), indent=1) + "\n")
        if rep.series:
            plot_controller(rep, report_dir / "replay_controller.png")
    return 0 if rep.passed else 1


def _resimulate(args, session, overrides: dict, report_dir: Path | None) -> int:
    from evaluation.replay import print_resim_report, resimulate  # why: start-up time

    rep = resimulate(session, file=args.file, run=args.run, strategy=args.strategy, overrides=overrides,
                     params_file=args.params_file, plot=report_dir / "resimulation.png" if report_dir else None)
    print_resim_report(rep)
    if report_dir is not None:
        (report_dir / "resimulation.json").write_text(json.dumps(rep.as_dict(), indent=1) + "\n")
    return 0 if rep.identical else 1


def _to_bus(args) -> int:
    # why: start-up time
    from hil.bus import BusError, bus_config_from_args, open_bus  # why: start-up time
    from hil.proc import stop_on_signals  # why: start-up time
    from hil.recording.reader import RecordingReadError, read  # why: start-up time
    from hil.recording.replay_bus import replay_to_bus  # why: start-up time

    try:  # a file that cannot be replayed is refused before a bus (or a broker) is started for it
        next(iter(read(args.file, topics=["/can/raw"], include_attachments=False)), None)
    except RecordingReadError as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    try:
        handle = open_bus(bus_config_from_args(args, node_name="replay"))
    except (BusError, ValueError) as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 2
    try:
        with handle:
            stats = replay_to_bus(args.file, handle.bus, speed=args.speed, loop=args.loop, stop=stop,
                                  progress=sys.stderr.isatty())
    except RecordingReadError as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 2
    print(stats.to_json())
    if stats.error:
        print(f"hil replay: {stats.error}", file=sys.stderr)
        return 1
    return 0


def _to_dashboard(args) -> int:
    # why: start-up time
    from hil.proc import stop_on_signals  # why: start-up time
    from hil.recording.reader import RecordingReadError  # why: start-up time
    from hil.recording.replay_telemetry import replay_to_dashboard  # why: start-up time
    from hil.telemetry.session import open_session  # why: start-up time

    stop = stop_on_signals()
    try:
        session = open_session("replay", config_file=args.zenoh_config)
    except Exception as exc:  # zenoh raises its own error type
        print(f"hil replay: cannot open the Zenoh session: {exc}", file=sys.stderr)
        return 2
    try:
        stats = replay_to_dashboard(args.file, session, speed=args.speed, loop=args.loop, stop=stop,
                                    start_paused=args.paused)
    except RecordingReadError as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 2
    finally:
        session.close()
    print(stats.to_json())
    return 0
