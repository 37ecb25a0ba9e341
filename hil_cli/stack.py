"""`hil up`: the main job. The bus, the controller, the plant and the dashboard, each its own process.

Start order: the bus (vcan0 if present, else the local bus, started here), the controller (waits for
frames), the plant (time master; runs the default HDLC at once, then again every few seconds unless told
otherwise), the dashboard. The URL is printed once everything is up; then each finished run is one line, the
plant's own (hil.core.run_line), unless ``--quiet``. Ctrl-C, SIGTERM or SIGHUP (a closed
terminal) stops the processes this command started, by PID, newest first, and waits for each. Should this
command itself die (SIGKILL), every process it started follows within seconds: each holds a lifeline pipe
to it (hil.proc). A closed stdout loses the output, nothing else.

Everything listens on loopback only, unless ``--expose ADDR``: the dashboard then binds ADDR and every service's
Zenoh port listens on ADDR as well; it needs the shared token (``HIL_TOKEN`` or ``--token-file``, checked before
anything starts, exit 2 without), which the children inherit through the environment, and each exposed socket is
named in a warning line. The CAN hub has no authentication, so ``--expose`` leaves it on loopback unless
``--expose-hub`` says otherwise (hil.security).
"""

from __future__ import annotations

import dataclasses
import os
import time

from hil import argtypes as at
from hil import proc, supervise
from hil.bus import BusError, add_bus_arguments, bus_argv, bus_config_from_args, open_bus, resolve_backend
from hil.core.run_line import is_run_line
from hil.core.types import MU_MAX, MU_MIN
from hil.hub import hub_reachable, is_loopback
from hil.security import SecurityError, add_exposure_arguments, is_wildcard, resolve_token

SERVICE_STOP_S = 10.0    # a service's stop (it writes its logs) before SIGKILL
DASHBOARD_STOP_S = 3.0   # a viewer holds nothing to save: the stack's stop does not wait longer for it


def add_arguments(parser) -> None:
    from plant_svc.core.manoeuvres import SCENARIOS  # why: start-up time (numpy, scipy)

    parser.add_argument("--manoeuvre", default="hdlc", choices=sorted(SCENARIOS),
                        help="manoeuvre of the runs (default hdlc = ISO 3888-1)")
    parser.add_argument("--speed", type=at.kmh, default=90.0, metavar="KMH", help="entry speed in km/h, (0, 250] "
                        "(default 90)")
    parser.add_argument("--mu", type=at.number(float, lo=MU_MIN, hi=MU_MAX), default=0.85, metavar="MU",
                        help=f"road adhesion, [{MU_MIN:g}, {MU_MAX:g}] (default 0.85)")
    parser.add_argument("--strategy", default="proposed", choices=["proposed", "dyn", "mpc", "passive"],
                        help="control strategy (default proposed)")
    parser.add_argument("--params-file", metavar="JSON", type=at.input_file,
                        help="start the controller on this parameter set (a JSON file written by the dashboard's "
                             "Save set, the calibration plane or `hil tune`); checked before anything starts")
    parser.add_argument("--param-dir", metavar="DIR", type=at.output_dir,
                        help="the only folder the calibration plane's save/load (the dashboard's Save set / Load set) "
                             "may write and read; relative paths resolve there (default: anywhere the controller "
                             f"may, or {EXPOSED_PARAM_DIR} with --expose)")
    parser.add_argument("--no-autostart", action="store_true", help="wait for Start on the dashboard")
    parser.add_argument("--once", action="store_true", help="do not repeat the run when it finishes")
    parser.add_argument("--port", type=at.port, default=8080, help="dashboard HTTP port on 127.0.0.1, or on ADDR "
                        "with --expose (default 8080)")
    parser.add_argument("--no-dashboard", action="store_true", help="run without the web dashboard")
    parser.add_argument("--dashboard-hz", type=at.number(float, lo=1, hi=60, unit="Hz"), default=25.0, metavar="HZ",
                        help="dashboard GUI push rate, 1..60 (default 25)")
    parser.add_argument("--duration", type=at.seconds, metavar="S", help="stop everything after S seconds")
    parser.add_argument("--record", metavar="DIR", type=at.output_dir,
                        help="also record the session to MCAP files in DIR (hil record)")
    parser.add_argument("--timing-out", metavar="DIR", type=at.output_dir,
                        help="the services write their per-cycle stage timestamps here when they stop (hil bench "
                             "reads them)")
    parser.add_argument("--quiet", action="store_true",
                        help="no line for each finished run (the start-up lines and errors still show)")
    parser.add_argument("--no-rt", action="store_true", help="run the services without SCHED_FIFO, mlockall and the "
                        "gc freeze")
    add_exposure_arguments(parser, what="the dashboard and every Zenoh port; the CAN hub only with --expose-hub")
    parser.add_argument("--expose-hub", action="store_true",
                        help="with --expose and --bus hub: the CAN hub listens on ADDR too (python-can-remote has NO "
                             "authentication: whoever reaches its port shares the bus)")
    add_bus_arguments(parser)


EXPOSED_PARAM_DIR = "out/params"   # an exposed stack's save/load stay inside it unless --param-dir says otherwise


def param_dir_argv(args) -> list[str]:
    """The controller's --param-dir: the user's, or on an exposed stack EXPOSED_PARAM_DIR, so that a page with the
    token cannot have the controller read or write files anywhere its user may."""
    directory = args.param_dir or (EXPOSED_PARAM_DIR if args.expose else None)
    if directory is None:
        return []
    os.makedirs(directory, exist_ok=True)
    return ["--param-dir", os.path.abspath(directory)]


def _exposure_argv(args) -> list[str]:
    """The options that make a child listen where this command was told to, and connect where it was told."""
    out = ["--expose", args.expose] if args.expose else []
    for ep in args.zenoh_connect:
        out += ["--zenoh-connect", ep]
    return out


class _Stopped(Exception):
    """A stop signal came while a child was starting."""


def _contract_traffic(bus, listen_s: float = 0.3) -> str | None:
    """What contract traffic the bus already carries (PLANT_STATUS or CTRL_STATUS within ``listen_s``), or None.
    Every plant sends PLANT_STATUS each 10 ms, idle or not, so 0.3 s is 30 chances to see one."""
    from hil.contract import load_codec  # why: start-up time (cantools), once the bus is open

    codec = load_codec()
    ids = {codec.spec("PLANT_STATUS").frame_id: "a plant's PLANT_STATUS",
           codec.spec("CTRL_STATUS").frame_id: "a controller's CTRL_STATUS"}
    deadline = time.monotonic() + listen_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None and not msg.is_error_frame and msg.arbitration_id in ids:
            return ids[msg.arbitration_id]
    return None


def _preflight(args, console) -> tuple | None:
    """(bus config, the hub's listen address), or None (exit 2) when the options are refused: checked before
    anything starts (--expose without a token, --expose-hub without a hub, a bad --params-file or --record)."""
    try:
        resolve_token(args)
        if args.expose_hub and not args.expose:
            raise SecurityError("--expose-hub needs --expose ADDR")
        config = bus_config_from_args(args, lockstep=False, node_name="up")
        if args.params_file:  # the controller would refuse it after the bus is up: say so now
            from controller_svc.params.store import ParameterError, ParameterStore  # why: only with --params-file

            try:
                store = ParameterStore()
                store.load_json(args.params_file)
                if (err := store.commit().error) is not None:
                    raise ParameterError(err)
            except ParameterError as exc:
                raise ValueError(f"--params-file: {exc}") from exc
        if args.expose_hub and resolve_backend(config) != "hub":
            raise SecurityError(f"--expose-hub: the bus is {resolve_backend(config)}, not the hub (the local bus is "
                                "a Unix socket and listens on no network); add --bus hub")
    except (SecurityError, ValueError) as exc:
        console.err(f"hil up: {exc}")
        return None
    hub_listen = config.hub_host
    if args.expose_hub:
        # The hub listens on ADDR; this command and its children reach it there (on loopback for a wildcard).
        hub_listen = args.expose
        config = dataclasses.replace(config, hub_host="127.0.0.1" if is_wildcard(args.expose) else args.expose,
                                     allow_remote_hub=True)
    if args.record:
        try:  # a directory we cannot write is the user's to fix first
            os.makedirs(args.record, exist_ok=True)
            if not os.access(args.record, os.W_OK):
                raise PermissionError(f"{args.record} is not writable")
        except OSError as exc:
            console.err(f"hil up: --record {args.record}: {exc.strerror or exc}")
            return None
    return config, hub_listen


class _Stack:
    """The processes of one `hil up`, each in its own session (a Ctrl-C in the terminal reaches this process
    only, which stops the children in order) and each holding a lifeline to this process."""

    def __init__(self, args, console, stop):
        self.args = args
        self.console = console
        self.stop = stop
        self.children: list[supervise.Child] = []
        self.hub: list[supervise.Child] = []   # the hub, when started here: stopped after the bus is closed
        self.handle = None
        self.verbose = os.environ.get("HIL_UP_VERBOSE") == "1"

    def _echo(self, name: str, line: str) -> None:
        if name == "plant" and is_run_line(line):   # as the plant wrote it: the text of its run_end event
            if not self.args.quiet:
                self.console.say(line)
            return
        if self.verbose or "Traceback" in line or "Error" in line or line.startswith("dashboard on") \
                or line.startswith("hil record:") or "listening beyond loopback" in line:
            self.console.say(f"[{name}] {line}")

    def spawn(self, name: str, module_argv: list[str], into: list | None = None) -> supervise.Child:
        child = supervise.start(name, supervise.module_argv(*module_argv),
                                on_line=lambda line: self._echo(name, line))
        (self.children if into is None else into).append(child)
        return child

    def ready(self, child: supervise.Child, marker: str, timeout_s: float, what: str) -> str:
        line = child.wait_line(marker, timeout_s, stop=self.stop)
        if line is None:
            if self.stop.is_set():
                raise _Stopped
            raise RuntimeError(f"the {what} did not start:\n" + child.tail(20))
        return line

    def open_bus(self, config, hub_listen: str):
        """The bus (starting the hub here when it is needed and none answers), checked for another stack's
        traffic. Raises BusError or ValueError."""
        if (resolve_backend(config) == "hub" and config.autostart_hub
                and not hub_reachable(config.hub_host, config.hub_port)):
            # Started here rather than by open_bus, so that it holds a lifeline to this process as well.
            if not is_loopback(hub_listen) and not self.args.expose_hub:
                raise BusError(f"hub host {config.hub_host!r} is not a loopback address (to expose the hub: "
                               "--expose ADDR --expose-hub)")
            started = self.spawn("hub", ["hil.hub", "--host", hub_listen, "--port", str(config.hub_port),
                                         *(["--allow-remote"] if self.args.expose_hub else [])], into=self.hub)
            deadline = time.monotonic() + 10
            while not hub_reachable(config.hub_host, config.hub_port):
                if not started.alive or time.monotonic() > deadline:
                    raise BusError(f"the CAN hub did not start at {config.hub_host}:{config.hub_port}:\n"
                                   + started.tail(10))
                time.sleep(0.02)
        self.handle = open_bus(config)
        busy = _contract_traffic(self.handle.bus)
        if busy:
            raise BusError(f"the bus already carries {busy} (another hil up, or a plant or controller of its "
                           "own): two stacks on one bus would answer each other's frames. Stop it, or give "
                           "this one its own bus (--channel NAME on the local bus, --hub-port on the hub)")

    def start_services(self, config) -> supervise.Child | None:
        """Recorder (with --record), controller, plant and dashboard, each ready; returns the recorder."""
        args, handle = self.args, self.handle
        bus_args = bus_argv(config, handle.backend)
        expose_args = _exposure_argv(args)
        rt_args = (["--timing-out", args.timing_out] if args.timing_out else []) + (["--no-rt"] if args.no_rt
                                                                                     else [])
        where = (f"hub ws://{config.hub_host}:{config.hub_port}/" if handle.backend == "hub"
                 else f"{handle.backend} {config.channel}")
        if handle.backend == "local":
            rate = getattr(handle.bus, "bitrate", 0)
            where += f" at {rate} bit/s" if rate else " (instant)"
        self.console.say(f"hil up: bus on {where}{' (started)' if handle.hub or self.hub else ''}")
        recorder = None
        if args.record:
            # First, so the recording holds the controller's start (replay --to controller is then exact).
            recorder = self.spawn("recorder", ["hil_cli", "record", "--out", args.record, "--manoeuvre",
                                               args.manoeuvre, "--strategy", args.strategy, "--speed",
                                               str(args.speed), "--mu", str(args.mu), *expose_args, *bus_args])
            ready = self.ready(recorder, "READY", 30, "recorder")
            self.console.say(f"hil up: recording to {ready.removeprefix('READY').strip()}")
        params_args = ["--params-file", os.path.abspath(args.params_file)] if args.params_file else []
        ctrl = self.spawn("controller", ["controller_svc", "--strategy", args.strategy, "--telemetry",
                                         *params_args, *param_dir_argv(args), *rt_args, *expose_args, *bus_args])
        self.ready(ctrl, "READY", 30, "controller")
        plant_argv = ["hil_cli", "plant", "serve", "--manoeuvre", args.manoeuvre, "--speed", str(args.speed),
                      "--mu", str(args.mu), *rt_args, *expose_args, *bus_args]
        if not args.no_autostart:
            plant_argv.append("--autostart")
        if args.once:
            plant_argv.append("--no-loop")
        plant = self.spawn("plant", plant_argv)
        self.ready(plant, "READY", 30, "plant")
        url = None
        if not args.no_dashboard:
            # The Status tab's measured bus load comes from the local bus's broker, so it must know which one.
            bus_channel = ["--bus-channel", config.channel] if handle.backend == "local" else []
            dash = self.spawn("dashboard", ["dashboard", "--port", str(args.port), "--scenario", args.manoeuvre,
                                            "--frame-hz", str(args.dashboard_hz), *bus_channel, *expose_args])
            self.ready(dash, "dashboard on", 60, "dashboard")
            dash.stop_timeout_s = DASHBOARD_STOP_S
            host = args.expose or "127.0.0.1"
            url = f"http://{f'[{host}]' if ':' in host else host}:{args.port}/"
        self.console.say(f"hil up: controller pid {ctrl.pid}, plant pid {plant.pid}"
                         + (f", dashboard {url}" if url else ""))
        self.console.say(f"hil up: {args.manoeuvre} at {args.speed:g} km/h, mu {args.mu:g}, {args.strategy}"
                         + ("" if args.no_autostart else (", once" if args.once else ", repeating"))
                         + "; Ctrl-C stops")
        return recorder

    def watch(self, recorder) -> int:
        """Until a stop signal, --duration or a child's exit (exit 1); a recorder that fails is only reported."""
        deadline = None if self.args.duration is None else time.monotonic() + self.args.duration
        while not self.stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if recorder is not None and not recorder.alive:
                # A recorder that failed must not take the stack down with it: say so and go on.
                self.console.err(f"hil up: the recorder exited with {recorder.returncode}; the stack keeps "
                                 "running:\n" + recorder.tail(5))
                self.children.remove(recorder)
                recorder = None
            dead = [c for c in self.children + self.hub if not c.alive]
            if dead:
                c = dead[0]
                self.console.err(f"hil up: {c.name} exited with {c.returncode}:\n" + c.tail(20))
                return 1
            self.stop.wait(0.2)
        return 0

    def close(self) -> None:
        """Every child by PID, newest first (SIGKILL after SERVICE_STOP_S, the dashboard after DASHBOARD_STOP_S),
        then the bus, then the hub started here. A child that had to be killed is named, with its last lines."""
        if self.children or self.handle is not None or self.hub:
            self.console.say("hil up: stopping")
        killed = supervise.stop_all(self.children, timeout_s=SERVICE_STOP_S)
        if self.handle is not None:
            self.handle.close()
        killed += supervise.stop_all(self.hub, timeout_s=SERVICE_STOP_S)
        for child in killed:
            self.console.err(f"hil up: the {child.name} did not stop within {child.stop_wait_s(SERVICE_STOP_S):g} s "
                             f"and was killed; its last lines:\n{child.tail(40)}")


def run(args) -> int:
    console = proc.Console()
    checked = _preflight(args, console)
    if checked is None:
        return 2
    config, hub_listen = checked
    stop = proc.StopEvent()
    stack = _Stack(args, console, stop)
    try:
        try:
            stack.open_bus(config, hub_listen)
        except (BusError, ValueError) as exc:
            console.err(f"hil up: {exc}")
            return 2
        return stack.watch(stack.start_services(config))
    except RuntimeError as exc:
        console.err(f"hil up: {exc}")
        return 1
    except _Stopped:
        return 0
    finally:
        stack.close()
        stop.restore()
