"""`hil bench jitter` and `hil bench latency`: the timing suites, one runner with two views of the same runs.

Each run starts the real stack (`hil up --no-dashboard`: bus, controller, plant, repeating HDLC, the services
SCHED_FIFO with mlockall and the gc frozen) on a private bus and private Zenoh ports, skips a warm-up, and then
measures for `--duration` seconds, in that same window, the reference: cyclictest at a 10 ms interval
(`-i 10000 -p 10 -m -t 1`, histogram and per-sample output) or, where cyclictest is missing, a minimal Python
loop (absolute 10 ms deadlines, sleep, wake-up lateness; SCHED_FIFO 10 and mlockall as well). When the window
closes the stack stops, the services write their per-cycle stage timestamps (hil.timing), and a pair of tiny
processes pings over a private bus of the same backend (200 pings, one every 10 ms: one frame each way, and
the stack's 7 frames out and 4 back), so the stack's own overhead shows beside its end-to-end latency.

`--load cpu` adds one CPU hog per core, `--load bus` a flood of 8-byte frames on 0x700-0x7DF (below every
contract ID and XCP's 0x7E0/0x7E1 in priority) at `--bus-load-pct` of 500 kbit/s from a separate process on
the stack's bus (and on the ping's); with `--load` the runner measures the unloaded run and each loaded one,
side by side. `--bus local,hub` runs each backend in turn. The analysis is hil.latency (definitions there and
in the README's "Timing" section). Output in `--out`: bench.json (everything), summary.txt (the screen
printed), lateness_<run>.png and latency_<run>.png, and per run the raw timing files and the reference's
output.

Exit status: 0 done (and with --check every threshold held), 1 a --check threshold failed (each is printed),
2 bad arguments, 3 the bench could not run (the stack or the reference did not start).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from hil import argtypes
from hil import latency as L

BUSES = ("auto", "socketcan", "hub", "local")
LOADS = ("cpu", "bus", "browser")
CHROMIUM = "/usr/bin/chromium"            # Debian's; run only inside a private network namespace
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader")
NETNS_ENV = "HIL_BENCH_PRIVATE_NETNS"     # set in the re-executed bench inside `unshare -n`
INTERVAL_US = 10_000
FLOOD_IDS = tuple(range(0x700, 0x7E0))     # 0x700-0x7DF: lower priority than every contract ID; not XCP's
PING_OUT_IDS = (0x120, 0x121, 0x122, 0x123, 0x124, 0x125, 0x12F)   # the plant's IDs, PLANT_STATUS last
PING_BACK_IDS = (0x100, 0x101, 0x108, 0x109)                        # the controller's, CTRL_STATUS last
PING_WARMUP = 20
STACK_READY = "Ctrl-C stops"
TAIL_MARGIN_S = 0.5                       # the stack runs on this long after the window
FIFO_PRIORITY = 10                        # hil.timing.DEFAULT_FIFO_PRIORITY, and cyclictest -p


class BenchError(RuntimeError):
    """The bench could not run (exit 3)."""


# ---------------------------------------------------------------------------------------------- arguments
def _number(conv, what: str, ok, out_of_range: str):
    """An argparse type: ``conv(text)``, refused as not ``what`` when it does not parse and with
    ``out_of_range`` (formatted with ``text`` and ``v``) when ``ok(v)`` is false."""
    def parse(text: str):
        try:
            v = conv(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(out_of_range.format(text=text, v=v))
        return v
    return parse


_duration = _number(float, "a number of seconds", lambda v: math.isfinite(v) and 0 < v <= 86_400,
                    "duration {text} s not in (0, 86400]")
_warmup = _number(float, "a number of seconds", lambda v: math.isfinite(v) and 0 <= v <= 600,
                  "warm-up {text} s not in [0, 600]")
_pct = _number(float, "a percentage", lambda v: 0 < v <= 100, "bus load {text} % not in (0, 100]")
_pings = _number(int, "a whole number", lambda v: 10 <= v <= 100_000, "pings {v} not in [10, 100000]")
_port = _number(int, "a port", lambda v: 1024 <= v < 65536, "port {v} not in [1024, 65535]")


def _bus_list(text: str) -> list[str]:
    out = []
    for token in (t.strip() for t in text.split(",")):
        if token == "virtual":
            raise argparse.ArgumentTypeError("the virtual bus is in-process only; the stack needs local, hub or "
                                             "socketcan")
        if token not in BUSES:
            raise argparse.ArgumentTypeError(f"unknown bus {token!r}; choose from {', '.join(BUSES)} "
                                             "(comma-separated for several)")
        if token not in out:
            out.append(token)
    return out


def _load_list(text: str) -> list[str]:
    out = []
    for token in (t.strip() for t in text.split(",")):
        if token not in LOADS:
            raise argparse.ArgumentTypeError(f"unknown load {token!r}; choose from cpu, bus, browser (comma-separated)")
        if token not in out:
            out.append(token)
    return out


VIEWS = {
    "jitter": ("cycle jitter of the plant and the controller against cyclictest",
               "Run the real stack and, in the same window, cyclictest (or a Python reference loop); print the "
               "plant's wake-up lateness and period error, the controller's answer period, compute time and cycle "
               "kinds, and the ratios to the reference. Writes the full report (bench.json) as `hil bench "
               "latency` does."),
    "latency": ("end-to-end latency sensor TX -> command RX, broken down, against the bare transport",
                "Run the real stack and, in the same window, cyclictest (or a Python reference loop); print the "
                "end-to-end latency from the plant's sensor TX to its receipt of the controller's answer, broken "
                "down into transport out, queue/decode, compute, encode/send and transport back, beside the bare "
                "transport round trip on the same backend, the bus load and what a real 500 kbit/s bus would add. "
                "Writes the full report (bench.json) as `hil bench jitter` does."),
}


def add_parsers(sub) -> None:
    """`hil bench jitter` and `hil bench latency` under `sub` (the `bench` subparsers)."""
    epilog = (f"--check thresholds (hil.latency): mean plant period within {L.MEAN_PERIOD_TOLERANCE:.0%} of 10 ms; "
              f"period std/period <= {L.STD_OVER_PERIOD_MAX:g}; end-to-end p99 <= {L.E2E_P99_MAX_NS / 1e6:g} ms; "
              "degraded controller cycles <= the reference's stalls (samples > 5 ms late) in the same run; our p99 "
              f"wake-up lateness <= max({L.LATENESS_RATIO_MAX:g} x the reference's p99, "
              f"{L.LATENESS_FLOOR_NS / 1e6:g} ms). Exit 0 done, 1 a threshold failed (--check), 2 bad "
              "arguments, 3 the bench could not run.")
    for name, (help_text, description) in VIEWS.items():
        p = sub.add_parser(name, help=help_text, description=" ".join([description, *__doc__.split("\n\n")[1:3]]),
                           epilog=epilog)
        add_arguments(p)
        p.set_defaults(func=run, view=name)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=_duration, default=60.0, metavar="S",
                   help="measured window per run in seconds, after the warm-up (default 60)")
    p.add_argument("--warmup", type=_warmup, default=3.0, metavar="S",
                   help="seconds of the running stack skipped before the window (default 3)")
    p.add_argument("--bus", type=_bus_list, default=["auto"], metavar="LIST",
                   help="bus backend(s), comma-separated, each run in turn: auto (what `hil up` picks: socketcan "
                        "if vcan0 exists, else the hub), socketcan, hub, local (default auto)")
    p.add_argument("--load", type=_load_list, default=[], metavar="LIST",
                   help="also run under load: cpu (one busy process per core), bus (a frame flood on 0x700-0x7DF "
                        "from a separate process), browser (the dashboard with headless Debian Chromium viewing it; "
                        "the whole bench then runs in a private network namespace), or a list such as cpu,bus "
                        "(each alone and all together); the unloaded run comes first")
    p.add_argument("--bus-load-pct", type=_pct, default=50.0, metavar="P",
                   help="--load bus: the flood's worst-case load in %% of 500 kbit/s (default 50)")
    p.add_argument("--reference", choices=["auto", "cyclictest", "python"], default="auto",
                   help="the reference loop: cyclictest (rt-tests), the Python loop, or auto: cyclictest where "
                        "installed (default auto)")
    p.add_argument("--pings", type=_pings, default=200, metavar="N",
                   help="bare transport round trips per burst shape, one per 10 ms (default 200)")
    p.add_argument("--out", metavar="DIR", type=argtypes.output_dir,
                   help="output directory (default out/bench/<timestamp>)")
    p.add_argument("--check", action="store_true", help="exit 1 when a threshold fails (see below), printing which")
    p.add_argument("--channel", metavar="NAME",
                   help="local bus: channel name prefix of the private buses (default bench-<pid>)")
    p.add_argument("--hub-port", type=_port, metavar="P",
                   help="hub: the stack's private hub port, which must be free (default: a free port)")
    p.add_argument("--strategy", default="proposed", choices=["proposed", "dyn", "mpc", "passive"],
                   help="control strategy of the stack (default proposed)")
    p.add_argument("--no-rt", action="store_true",
                   help="services, ping pair and reference without SCHED_FIFO and mlockall (plain scheduler)")


# ------------------------------------------------------------------------------------------------ processes
@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    lines: list[str] = field(default_factory=list)
    keep: list[str] = field(default_factory=list)   # lines worth keeping whole (real-time set-up, stats)

    def wait_line(self, marker: str, timeout_s: float, tick=None) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(marker in line for line in self.lines):
                return True
            if self.proc.poll() is not None:
                time.sleep(0.1)  # the pump may still hold the last lines
                return any(marker in line for line in self.lines)
            if tick is not None:
                tick()
            time.sleep(0.05)
        return False

    def tail(self, n: int = 20) -> str:
        return "\n".join(self.lines[-n:])


_STATS_LINE = re.compile(r"^\[(plant|controller)\] \{")


def _pump(child: Child) -> None:
    for line in child.proc.stdout:
        line = line.rstrip("\n")
        child.lines.append(line)
        if "real time" in line or "not permitted" in line or _STATS_LINE.match(line):
            child.keep.append(line)
        if len(child.lines) > 4000:
            del child.lines[:2000]


class Processes:
    """Every process this runner starts, each in its own session; stopped by PID, newest first."""

    def __init__(self):
        self.children: list[Child] = []

    def spawn(self, name: str, argv: list[str], *, env: dict | None = None, stdout=None) -> Child:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout or subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True, env=env)
        child = Child(name, proc)
        self.children.append(child)
        if stdout is None:
            threading.Thread(target=_pump, args=(child,), daemon=True).start()
        return child

    @staticmethod
    def stop(child: Child, sig: int = signal.SIGTERM, timeout_s: float = 15.0) -> int | None:
        if child.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                child.proc.send_signal(sig)
            try:
                child.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(10)
        return child.proc.returncode

    def stop_all(self) -> None:
        for child in reversed(self.children):
            self.stop(child)
        self.children.clear()


def _worker_argv(role: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "hil_cli.bench", "--worker", role, *extra]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_range(n: int) -> int:
    """A base port with n free consecutive loopback ports (HIL_ZENOH_BASE_PORT)."""
    from hil.telemetry.session import SessionConfigError, free_base_port

    try:
        return free_base_port(n)
    except SessionConfigError:
        raise BenchError("no free range of loopback ports for Zenoh") from None


# ------------------------------------------------------------------------------------------------- progress
class Progress:
    """A rich progress bar on stderr when it is a terminal, else one line per phase."""

    def __init__(self, total_s: float):
        self.bar = None
        if sys.stderr.isatty():
            from rich.console import Console
            from rich.progress import BarColumn, TextColumn, TimeRemainingColumn
            from rich.progress import Progress as RichProgress

            self.bar = RichProgress(TextColumn("{task.description}"), BarColumn(), TimeRemainingColumn(),
                                    console=Console(stderr=True), transient=True)
            self.task = self.bar.add_task("hil bench", total=total_s)
            self.bar.start()
        self.done_s = 0.0
        self._mark = None

    def phase(self, text: str) -> None:
        if self.bar is not None:
            self.bar.update(self.task, description=text)
        else:
            print(f"hil bench: {text}", file=sys.stderr, flush=True)

    def start_timed(self) -> None:
        self._mark = time.monotonic()

    def tick(self) -> None:
        if self.bar is not None and self._mark is not None:
            now = time.monotonic()
            self.done_s += now - self._mark
            self._mark = now
            self.bar.update(self.task, completed=self.done_s)

    def end_timed(self) -> None:
        self.tick()
        self._mark = None

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _wait(seconds: float, progress: Progress) -> None:
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        time.sleep(min(left, 0.2))
        progress.tick()


# ------------------------------------------------------------------------------------------------- one run
@dataclass
class RunSpec:
    bus: str                  # resolved backend
    requested: str
    loads: tuple[str, ...]

    @property
    def label(self) -> str:
        return "+".join((self.bus, *self.loads))


def plan_runs(buses: list[str], loads: list[str], resolve) -> list[RunSpec]:
    """Per bus: the unloaded run, then each load alone, then all loads together (when more than one)."""
    sets: list[tuple[str, ...]] = [()]
    sets += [(x,) for x in loads]
    if len(loads) > 1:
        sets.append(tuple(loads))
    runs, seen = [], set()
    for requested in buses:
        backend = resolve(requested)
        for s in sets:
            spec = RunSpec(backend, requested, s)
            if spec.label not in seen:
                seen.add(spec.label)
                runs.append(spec)
    return runs


def _bus_options(backend: str, channel: str, hub_port: int) -> list[str]:
    return ["--bus", backend, "--channel", channel, "--hub-port", str(hub_port)]


def _reference_argv(kind: str, n: int, json_path: Path, out_path: Path, no_rt: bool) -> list[str]:
    if kind == "cyclictest":
        rt = [] if no_rt else ["-p", str(FIFO_PRIORITY), "-m"]
        return [shutil.which("cyclictest") or "cyclictest", "-i", str(INTERVAL_US), *rt, "-t", "1", "-l", str(n),
                "-h", "20000", "-v", f"--json={json_path}"]
    return _worker_argv("pyref", "--n", str(n), "--interval-us", str(INTERVAL_US), "--out", str(out_path),
                        *(["--no-rt"] if no_rt else []))


def _ping(spec: RunSpec, args, procs: Processes, run_dir: Path, progress: Progress) -> dict:
    """The bare transport round trip on a private bus of the same backend (with the run's load)."""
    from hil.bus import HubProcess, LocalBrokerProcess

    broker = None
    channel, port = "vcan0", free_port()
    if spec.bus == "hub":
        broker = HubProcess("127.0.0.1", port)
    elif spec.bus == "local":
        channel = f"{_channel_prefix(args)}-ping-{os.getpid()}"
        broker = LocalBrokerProcess(channel)
    opts = _bus_options(spec.bus, channel, port)
    rt = ["--no-rt"] if args.no_rt else []
    started = []
    try:
        if "bus" in spec.loads:
            flood = procs.spawn("ping-flood", _worker_argv("flood", *opts, "--pct", str(args.bus_load_pct)))
            started.append(flood)
            if not flood.wait_line("READY", 30):
                raise BenchError("the ping bus's flood did not start:\n" + flood.tail())
        echo = procs.spawn("echo", _worker_argv("echo", *opts, *rt))
        started.append(echo)
        if not echo.wait_line("READY", 30):
            raise BenchError("the ping echo did not start:\n" + echo.tail())
        pinger = procs.spawn("ping", _worker_argv("ping", *opts, "--n", str(args.pings), *rt))
        started.append(pinger)
        timeout = 2 * (args.pings + PING_WARMUP) * 0.01 * 2 + 60
        deadline = time.monotonic() + timeout
        while pinger.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
            progress.tick()
        if pinger.proc.poll() is None:
            raise BenchError("the ping did not finish")
        time.sleep(0.1)
        result = next((json.loads(line) for line in reversed(pinger.lines) if line.startswith("{")), None)
        if result is None:
            raise BenchError("the ping printed no result:\n" + pinger.tail())
    finally:
        for child in reversed(started):
            Processes.stop(child)
        if broker is not None:
            broker.close()
    (run_dir / "transport.json").write_text(json.dumps(result))
    return {"backend": spec.bus, "pings": args.pings, "spacing_ms": INTERVAL_US / 1000,
            "private_bus": True, "realtime": not args.no_rt,
            "rtt_1x1_ms": L.stats_ms(result["rtt_1x1_ns"]), "rtt_7x4_ms": L.stats_ms(result["rtt_7x4_ns"]),
            "lost": result["lost"]}


def _channel_prefix(args) -> str:
    return args.channel or f"bench-{os.getpid()}"


def run_one(spec: RunSpec, index: int, args, out: Path, progress: Progress, reference_kind: str) -> dict:
    from hil.hub import hub_reachable
    from hil.localbus import broker_reachable

    run_dir = out / spec.label
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in run_dir.glob("timing_*.npz"):
        stale.unlink()
    channel, hub_port = "vcan0", args.hub_port or free_port()
    if spec.bus == "local":
        channel = f"{_channel_prefix(args)}-{index}"
        if broker_reachable(channel):
            raise BenchError(f"a local bus broker already answers on channel {channel!r}; pick another --channel")
    if spec.bus == "hub" and hub_reachable("127.0.0.1", hub_port):
        raise BenchError(f"something already listens on the hub port {hub_port}; pick a free --hub-port")
    zenoh_base = free_port_range(4)
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(zenoh_base), HIL_UP_VERBOSE="1")
    opts = _bus_options(spec.bus, channel, hub_port)
    n_samples = max(1, round(args.duration * 1e6 / INTERVAL_US))
    procs = Processes()
    info: dict = {"label": spec.label, "bus": spec.bus, "requested_bus": spec.requested, "load": list(spec.loads),
                  "channel": channel if spec.bus != "hub" else None,
                  "hub_port": hub_port if spec.bus == "hub" else None,
                  "zenoh_base_port": zenoh_base, "loadavg_start": list(os.getloadavg())}
    flood_stats = None
    try:
        progress.phase(f"{spec.label}: starting the stack")
        browser_load = "browser" in spec.loads
        dash_port = free_port()
        dashboard = ["--port", str(dash_port)] if browser_load else ["--no-dashboard"]
        stack = procs.spawn("stack", [sys.executable, "-m", "hil_cli", "up", *dashboard, *opts,
                                      "--strategy", args.strategy, "--duration",
                                      f"{args.warmup + args.duration + 300:g}", "--timing-out", str(run_dir),
                                      *(["--no-rt"] if args.no_rt else [])], env=env)
        if not stack.wait_line(STACK_READY, 180):
            raise BenchError(f"{spec.label}: the stack did not come up:\n{stack.tail()}")
        hogs = []
        if "cpu" in spec.loads:
            progress.phase(f"{spec.label}: starting {os.cpu_count()} CPU hogs")
            for k in range(os.cpu_count() or 1):
                hogs.append(procs.spawn(f"hog{k}", _worker_argv("hog")))
            for h in hogs:
                if not h.wait_line("READY", 30):
                    raise BenchError("a CPU hog did not start:\n" + h.tail())
        browser = None
        if browser_load:
            progress.phase(f"{spec.label}: attaching headless Chromium to the dashboard")
            browser = procs.spawn("browser", _worker_argv("browser", "--url", f"http://127.0.0.1:{dash_port}/"))
            if not browser.wait_line("READY", 120, tick=progress.tick):
                raise BenchError("the browser did not show the live dashboard:\n" + browser.tail())
        flood = None
        if "bus" in spec.loads:
            progress.phase(f"{spec.label}: starting the bus flood ({args.bus_load_pct:g} %)")
            flood = procs.spawn("flood", _worker_argv("flood", *opts, "--pct", str(args.bus_load_pct)))
            if not flood.wait_line("READY", 30):
                raise BenchError("the bus flood did not start:\n" + flood.tail())
        progress.phase(f"{spec.label}: warm-up {args.warmup:g} s")
        progress.start_timed()
        _wait(args.warmup, progress)
        if stack.proc.poll() is not None:
            raise BenchError(f"{spec.label}: the stack stopped during the warm-up:\n{stack.tail()}")
        progress.phase(f"{spec.label}: measuring {args.duration:g} s beside {reference_kind}")
        ref_json, ref_out = run_dir / "cyclictest.json", run_dir / "reference_samples.json"
        ref_txt = (run_dir / "cyclictest.txt").open("w") if reference_kind == "cyclictest" else None
        try:
            t_start = time.monotonic_ns()
            ref_argv = _reference_argv(reference_kind, n_samples, ref_json, ref_out, args.no_rt)
            info["reference_command"] = " ".join(Path(ref_argv[0]).name if k == 0 else x
                                                 for k, x in enumerate(ref_argv))
            info["reference_expected_samples"] = n_samples
            ref = procs.spawn("reference", ref_argv, stdout=ref_txt)
            deadline = time.monotonic() + 2 * args.duration + 60
            while time.monotonic() < deadline:
                try:
                    ref.proc.wait(0.05)  # returns as soon as it exits: the window's end is stamped right after
                    break
                except subprocess.TimeoutExpired:
                    progress.tick()
            if ref.proc.poll() is None:
                raise BenchError(f"{spec.label}: the reference did not finish in time")
            t_end = time.monotonic_ns()
        finally:
            if ref_txt is not None:
                ref_txt.close()
        if ref.proc.returncode != 0:
            raise BenchError(f"{spec.label}: the reference exited with {ref.proc.returncode}:\n{ref.tail()}")
        if reference_kind == "python":  # its window, not the interpreter's start-up before it
            own = json.loads(ref_out.read_text())
            t_start, t_end = own["start_ns"], own["end_ns"]
        if stack.proc.poll() is not None:
            raise BenchError(f"{spec.label}: the stack stopped during the window:\n{stack.tail()}")
        # A margin of cycles after the window, so that stopping the stack cuts no answer to a cycle inside it.
        _wait(TAIL_MARGIN_S, progress)
        if flood is not None:
            Processes.stop(flood)
            time.sleep(0.1)
            flood_stats = next((json.loads(x) for x in reversed(flood.lines) if x.startswith("{")), None)
        if browser is not None:
            Processes.stop(browser)
            time.sleep(0.1)
            info["browser"] = next((json.loads(x) for x in reversed(browser.lines) if x.startswith("{")), None)
        progress.phase(f"{spec.label}: stopping the stack")
        Processes.stop(stack, signal.SIGINT, timeout_s=90)
        time.sleep(0.1)
        info["stack_exit"] = stack.proc.returncode
        info["stack_lines"] = stack.keep[-20:]
        missing = [r for r in ("plant", "controller") if not (run_dir / f"timing_{r}.npz").exists()]
        if missing:
            raise BenchError(f"{spec.label}: no timing file from {', '.join(missing)}:\n{stack.tail()}")
        progress.phase(f"{spec.label}: bare transport round trip ({args.pings} pings)")
        transport = _ping(spec, args, procs, run_dir, progress)
        progress.end_timed()
    finally:
        procs.stop_all()
        progress.end_timed()
    info["loadavg_end"] = list(os.getloadavg())
    info["window"] = {"start_ns": t_start, "end_ns": t_end, "duration_s": round((t_end - t_start) / 1e9, 6)}
    return analyse(spec, info, run_dir, reference_kind, transport, flood_stats, args)


def _reference_samples(kind: str, run_dir: Path) -> tuple[np.ndarray, dict]:
    if kind == "cyclictest":
        text = (run_dir / "cyclictest.txt").read_text(errors="replace")
        lat = L.parse_cyclictest_verbose(text) * 1000
        extra = {"histogram_report": None}
        try:
            extra["histogram_report"] = L.cyclictest_histogram(json.loads((run_dir / "cyclictest.json").read_text()))
        except (OSError, ValueError, KeyError) as exc:
            extra["histogram_report_error"] = str(exc)
        return lat, extra
    lat = np.asarray(json.loads((run_dir / "reference_samples.json").read_text())["lateness_ns"], dtype=np.int64)
    return lat, {"loop": "absolute 10 ms deadlines, time.sleep, SCHED_FIFO 10 + mlockall unless --no-rt, gc off"}


def analyse(spec: RunSpec, info: dict, run_dir: Path, reference_kind: str, transport: dict, flood_stats, args) -> dict:
    from hil.contract import load_codec
    from hil.timing import load_timing

    plant = load_timing(run_dir, "plant")
    ctrl = load_timing(run_dir, "controller")
    window = (info["window"]["start_ns"], info["window"]["end_ns"])
    pj = L.plant_jitter(plant, window)
    cj = L.controller_jitter(ctrl, window)
    e2e, _ = L.end_to_end(plant, ctrl, window)
    lat, extra = _reference_samples(reference_kind, run_dir)
    ref = {**L.reference_summary(lat, reference_kind), **extra, "command": info.get("reference_command"),
           "expected_samples": info.get("reference_expected_samples")}
    codec = load_codec()
    plant_ids = [s.frame_id for s in codec.sent_by("PLANT")]
    ctrl_ids = [s.frame_id for s in codec.sent_by("CONTROLLER")]
    window_s = (window[1] - window[0]) / 1e9
    frames = {"plant": pj["cycles"] * len(plant_ids), "controller": cj["rows"] * len(ctrl_ids)}
    if flood_stats is not None:
        frames["flood"] = round(flood_stats["rate_fps"] * window_s)
    bus = L.bus_load(frames, window_s)
    bus["frames_per_cycle"] = {"plant": len(plant_ids), "controller": len(ctrl_ids)}
    if flood_stats is not None:
        bus["flood"] = {**flood_stats, "target_pct": args.bus_load_pct,
                        "ids": f"0x{FLOOD_IDS[0]:03X}-0x{FLOOD_IDS[-1]:03X}"}
    arbitration = {
        "note": "vcan and the hub have no arbitration and no wire time: a frame is delivered as soon as the "
                "software passes it on, so the measured transport is software alone",
        "unloaded": L.can_arbitration(plant_ids + ctrl_ids, len(plant_ids), len(ctrl_ids)),
        "under_flood": L.can_arbitration(plant_ids + ctrl_ids, len(plant_ids), len(ctrl_ids), FLOOD_IDS),
    }
    result = {**info, "reference_kind": reference_kind, "plant": pj, "controller": cj, "end_to_end": e2e,
              "reference": ref, "ratios_lateness": L.ratios(pj["lateness_ms"], ref["lateness_ms"]),
              "transport": transport, "bus_load": bus, "arbitration": arbitration,
              "timing_dropped_rows": {"plant": int(plant.get("dropped", 0)), "controller": int(ctrl.get("dropped", 0))}}
    result["checks"] = L.run_checks(pj, cj, e2e, ref)
    result["consistency"] = consistency(result)
    return result


def consistency(r: dict) -> dict:
    """The report's own invariants, each True when it holds (the test recomputes them independently)."""
    p, c, e, ref = r["plant"], r["controller"], r["end_to_end"], r["reference"]

    def ordered(s):
        return s["n"] == 0 or s["min"] <= s["p50"] <= s["p99"] <= s["p999"] <= s["max"]

    stats = [p["lateness_ms"], p["period_ms"], p["period_error_ms"], c["answer_period_ms"], c["compute_ms"],
             e["total_ms"], *e["parts_ms"].values(), ref["lateness_ms"]]
    out = {
        "plant_periods_are_cycles_minus_one": p["periods"] == max(p["cycles"] - 1, 0),
        "plant_lateness_samples_are_cycles": p["lateness_ms"]["n"] == p["cycles"],
        "plant_histogram_sums_to_cycles": sum(p["lateness_histogram"]["counts"]) == p["cycles"],
        "e2e_cycles_are_plant_cycles": e["plant_cycles"] == p["cycles"],
        "e2e_statuses_sum_to_cycles": e["answered"] + e["answered_on_held"] + e["late"] + e["missing"]
        == e["plant_cycles"],
        "e2e_total_samples_are_answered": e["total_ms"]["n"] == e["answered"],
        "e2e_parts_sum_to_total_per_cycle": e["max_abs_residual_ns"] == 0,
        "controller_rows_are_reaction_plus_deadline": c["rows"] == c["reaction_cycles"] + c["deadline_cycles"],
        "reference_histogram_sums_to_samples": sum(ref["lateness_histogram"]["counts"]) == ref["samples"],
        "percentiles_ordered": all(ordered(s) for s in stats),
    }
    rep = ref.get("histogram_report")
    if rep:
        out["cyclictest_cycles_are_samples"] = rep["cycles"] == ref["samples"]
        out["cyclictest_stalls_match_histogram"] = rep["over_stall_threshold"] == ref["stalls"]
    return out


# --------------------------------------------------------------------------------------------------- output
def _f(v, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{nd}f}"


def _pp(s: dict, a: str = "p50", b: str = "p99") -> str:
    return f"{_f(s[a])}/{_f(s[b])}"


_BROWSER_ROW = ("Browser on the dashboard, rendered frames/s", lambda r: _f((r.get("browser") or {}).get("fps"), 1))


def _rows_jitter() -> list:
    R = []
    R.append(("Plant cycle, 10 ms absolute deadlines (ms)", None))
    R.append(("  cycles in the window", lambda r: _f(r["plant"]["cycles"])))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  wake-up lateness {name}", lambda r, k=k: _f(r["plant"]["lateness_ms"][k])))
    R.append(("  period mean", lambda r: _f(r["plant"]["mean_period_ms"], 4)))
    R.append(("  period std/period", lambda r: _f(r["plant"]["std_over_period"], 4)))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max"), ("min", "min")):
        R.append((f"  period error {name}", lambda r, k=k: _f(r["plant"]["period_error_ms"][k])))
    R.append(("  overruns (period late > 1 period)", lambda r: _f(r["plant"]["overruns"])))
    R.append(("  skipped deadlines", lambda r: _f(r["plant"]["skipped_deadlines"])))
    R.append(("  stall events (> 5 ms late)", lambda r: _f(r["plant"]["stall_events"])))
    R.append(("Reference, same window (ms)", None))
    R.append(("  reference", lambda r: r["reference"]["kind"]))
    R.append(("  samples", lambda r: _f(r["reference"]["samples"])))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  wake-up lateness {name}", lambda r, k=k: _f(r["reference"]["lateness_ms"][k])))
    R.append(("  stalls (samples > 5 ms late)", lambda r: _f(r["reference"]["stalls"])))
    R.append(("Ours / reference, wake-up lateness", None))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  ratio {name}", lambda r, k=k: _f(r["ratios_lateness"][k], 2)))
    R.append(("Controller (ms)", None))
    R.append(("  answer period p50/p99", lambda r: _pp(r["controller"]["answer_period_ms"])))
    R.append(("  answer period max", lambda r: _f(r["controller"]["answer_period_ms"]["max"])))
    R.append(("  compute p50/p99", lambda r: _pp(r["controller"]["compute_ms"])))
    R.append(("  compute max", lambda r: _f(r["controller"]["compute_ms"]["max"])))
    R.append(("  deadline / held / degraded cycles", lambda r: "/".join(
        str(r["controller"][k]) for k in ("deadline_cycles", "held_cycles", "degraded_cycles"))))
    R.append(("  unanswered plant cycles (late+missing)", lambda r: _f(r["end_to_end"]["unanswered"])))
    R.append(_BROWSER_ROW)
    return R


def _rows_latency() -> list:
    R = []
    R.append(("End-to-end sensor TX -> command RX at the plant (ms)", None))
    R.append(("  answered / on held / late / missing", lambda r: "/".join(
        str(r["end_to_end"][k]) for k in ("answered", "answered_on_held", "late", "missing"))))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  total {name}", lambda r, k=k: _f(r["end_to_end"]["total_ms"][k])))
    R.append(("  total p99 over every plant cycle", lambda r: "beyond" if r["end_to_end"]["p99_all_cycles_ms"]
              is None else _f(r["end_to_end"]["p99_all_cycles_ms"])))
    for part in L.PARTS:
        R.append((f"  {L.PART_LABELS[part]} p50/p99",
                  lambda r, part=part: _pp(r["end_to_end"]["parts_ms"][part])))
    R.append(("  mean: total = sum of the parts' means", lambda r: f"{_f(r['end_to_end']['mean_total_ms'])}="
              f"{_f(r['end_to_end']['sum_of_part_means_ms'])}"))
    R.append(("Bare transport, same run (private bus, ms)", None))
    R.append(("  1 frame each way p50/p99", lambda r: _pp(r["transport"]["rtt_1x1_ms"])))
    R.append(("  7 out + 4 back p50/p99", lambda r: _pp(r["transport"]["rtt_7x4_ms"])))
    R.append(("  stack overhead p50 (e2e-7+4-compute)", lambda r: _f(_overhead(r))))
    R.append(("Bus load, worst case (%)", None))
    R.append(("  contract frames", lambda r: _f(r["bus_load"]["load_pct"]["plant"]
                                                + r["bus_load"]["load_pct"]["controller"], 2)))
    R.append(("  flood", lambda r: _f(r["bus_load"]["load_pct"].get("flood"), 2)))
    R.append(("  total", lambda r: _f(r["bus_load"]["total_pct"], 2)))
    R.append(("A real 500 kbit/s bus would add (us)", None))
    R.append(("  wire time of 7+4 frames", lambda r: _f(r["arbitration"]["unloaded"]["wire_time_us"], 0)))
    R.append(("  blocking by other traffic (2 x B)", lambda r: _f(_arb(r)["added_by_other_traffic_us"], 0)))
    R.append(("  e2e p99 + both (ms)", lambda r: _f(None if r["end_to_end"]["total_ms"]["p99"] is None else
                                                    r["end_to_end"]["total_ms"]["p99"]
                                                    + _arb(r)["round_trip_added_us"] / 1000)))
    R.append(("Context (ms)", None))
    R.append(("  controller compute p50/p99", lambda r: _pp(r["controller"]["compute_ms"])))
    R.append(("  plant wake-up lateness p99", lambda r: _f(r["plant"]["lateness_ms"]["p99"])))
    R.append(("  reference lateness p99", lambda r: _f(r["reference"]["lateness_ms"]["p99"])))
    R.append(("  reference stalls / degraded cycles", lambda r: f"{r['reference']['stalls']}/"
              f"{r['controller']['degraded_cycles']}"))
    R.append(_BROWSER_ROW)
    return R


def _arb(r: dict) -> dict:
    return r["arbitration"]["under_flood" if "bus" in r["load"] else "unloaded"]


def _overhead(r: dict):
    e = r["end_to_end"]["total_ms"]["p50"]
    t, c = r["transport"]["rtt_7x4_ms"]["p50"], r["controller"]["compute_ms"]["p50"]
    return None if None in (e, t, c) else round(e - t - c, 6)


def summary_text(report: dict, view: str) -> str:
    runs = report["runs"]
    rows = _rows_jitter() if view == "jitter" else _rows_latency()
    rows.append(("Checks (--check)", None))
    for k, chk in enumerate(runs[0]["checks"] if runs else []):
        rows.append((f"  {chk['name']}", lambda r, k=k: ("PASS " if r["checks"][k]["passed"] else "FAIL ")
                     + _f(r["checks"][k]["value"], 3 if isinstance(r["checks"][k]["value"], float) else 0)))
    labels = [r["label"] for r in runs]
    first = max(len(name) for name, _ in rows) + 2
    table = []
    for name, fn in rows:
        cells = None
        if fn is not None:
            cells = []
            for r in runs:
                try:
                    cells.append(fn(r))
                except (KeyError, TypeError, IndexError):
                    cells.append("-")
        table.append((name, cells))
    width = 2 + max([11, *(len(x) for x in labels), *(len(c) for _, cells in table if cells for c in cells)])
    s = report["settings"]
    lines = [f"hil bench {view}: {len(runs)} run(s) of {s['duration_s']:g} s after a {s['warmup_s']:g} s warm-up; "
             f"{report['host']['cpus']} CPUs; load average {report['host']['loadavg_start'][0]:.2f} at start, "
             f"{report['host']['loadavg_end'][0]:.2f} at end",
             f"reference: {runs[0]['reference']['command'] if runs else '-'}"]
    rt = sorted({x.split("] ", 1)[-1] for r in runs for x in r.get("stack_lines", []) if "real time" in x})
    lines += [f"services: {x}" for x in rt[:2]]
    lines.append("")
    lines.append(" " * first + "".join(x.rjust(width) for x in labels))
    for name, cells in table:
        lines.append(name if cells is None else name.ljust(first) + "".join(c.rjust(width) for c in cells))
    lines.append("")
    notes = []
    floored = [r["label"] for r in runs for chk in r["checks"] if chk["name"].startswith("wake-up") and chk["note"]]
    if floored:
        notes.append(f"Lateness check: 2x the reference's p99 is below the {L.LATENESS_FLOOR_NS / 1e6:g} ms floor in "
                     f"{', '.join(floored)}, so the floor applies (a C loop's wake-up is no fair bar for Python "
                     "services sharing 2 cores with their peer, the broker and the reference).")
    if view == "latency":
        notes.append("The five parts sum to the total for every cycle (telescoping stamps); means add up, "
                     "percentiles do not. Latency is over the answered cycles: an answer after the plant's next "
                     "deadline counts as late, not in the percentiles; 'over every plant cycle' counts those as "
                     "beyond the deadline.")
        notes.append("vcan and the hub have no arbitration and no wire time. On a real 500 kbit/s bus each direction "
                     "adds R = B + I + n*C: C = 135 bit = 270 us per 8-byte frame, B = C (one lower-priority frame "
                     "in transmission) when other traffic is present, I = 0 (no flood ID outranks 0x100-0x12F).")
    else:
        notes.append("Lateness = wake-up - absolute deadline; period error = period - 10 ms; stalls: wake-ups "
                     "> 5 ms late (cyclictest skips the swallowed periods, so one stall is one sample).")
    lines += notes
    lines.append(f"files: {report['out']}")
    return "\n".join(lines) + "\n"


def write_plots(report: dict, out: Path, parts_by_label: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for r in report["runs"]:
        label = r["label"]
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for key, name, color in (("plant", "plant wake-up (ours)", "tab:blue"),
                                 ("reference", f"{r['reference']['kind']} (reference)", "tab:orange")):
            h = r[key]["lateness_histogram"]
            edges = [*h["left_edges_us"], h["left_edges_us"][-1] * 10 ** 0.25]
            edges[0] = 0.5  # [0, 1 us) drawn from 0.5 us on the log axis
            ax.stairs(np.maximum(h["counts"], 0), edges, label=name, color=color, linewidth=1.6)
            p99 = r[key]["lateness_ms"]["p99"]
            if p99:
                ax.axvline(max(p99 * 1e3, 0.5), color=color, linestyle="--", linewidth=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wake-up lateness (us, log); dashed: p99")
        ax.set_ylabel("count (log)")
        ax.set_title(f"{label}: wake-up lateness, {r['plant']['cycles']} plant cycles vs "
                     f"{r['reference']['samples']} reference samples")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        path = out / f"lateness_{label}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path.name)

        parts = parts_by_label.get(label)
        if parts is None or len(parts["total"]) == 0:
            continue
        order = np.argsort(parts["total"], kind="stable")
        n = len(order)
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [3, 2]})
        x = 100.0 * (np.arange(n) + 1) / n
        ys = [np.clip(parts[p][order], 0, None) / 1e6 for p in L.PARTS]
        a1.stackplot(x, ys, labels=[L.PART_LABELS[p] for p in L.PARTS], alpha=0.85)
        a1.set_xlabel("cycles ranked by end-to-end latency (percentile)")
        a1.set_ylabel("ms (stacked; negative stamp differences drawn as 0)")
        a1.set_title(f"{label}: end-to-end latency, {n} answered cycles")
        a1.legend(fontsize=7, loc="upper left")
        a1.grid(True, alpha=0.3)
        picks = {"p50": order[min(max(math.ceil(0.5 * n) - 1, 0), n - 1)],
                 "p99": order[min(max(math.ceil(0.99 * n) - 1, 0), n - 1)], "max": order[-1]}
        names = ["mean", *picks]
        bottoms = np.zeros(len(names))
        for p in L.PARTS:
            vals = np.array([parts[p].mean(), *(parts[p][i] for i in picks.values())], dtype=float) / 1e6
            vals = np.clip(vals, 0, None)
            a2.bar(names, vals, bottom=bottoms, label=L.PART_LABELS[p])
            bottoms += vals
        a2.set_title("composition: mean and the p50 / p99 / max cycle")
        a2.set_ylabel("ms")
        a2.grid(True, axis="y", alpha=0.3)
        fig.tight_layout()
        path = out / f"latency_{label}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path.name)
    return written


# ---------------------------------------------------------------------------------------------------- main
def browser_missing() -> str | None:
    """Why a browser cannot be attached here, or None."""
    if not os.path.exists(CHROMIUM):
        return f"Debian chromium is not installed ({CHROMIUM}; apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (pip install playwright; no browser download is needed)"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (util-linux, iproute2) is missing"
    return None


def _rerun_in_private_netns(args, prog: str) -> int:
    """The same command inside `unshare -n` with only loopback up: Chromium never sees a real network."""
    why = browser_missing()
    if why:
        print(f"{prog}: --load browser: {why}", file=sys.stderr)
        return 2
    argv = getattr(args, "argv", None)
    if argv is None:
        print(f"{prog}: --load browser needs the command line (run it through `hil bench`)", file=sys.stderr)
        return 2
    print(f"{prog}: --load browser: running the bench in a private network namespace", file=sys.stderr, flush=True)
    inner = [sys.executable, "-m", "hil_cli", *argv]
    env = dict(os.environ, **{NETNS_ENV: "1"})
    try:
        return subprocess.call(["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *inner],
                               env=env)
    except KeyboardInterrupt:
        return 130


def _interrupt(*_) -> None:
    raise KeyboardInterrupt  # SIGTERM: stop like Ctrl-C, through every finally


def run(args) -> int:
    from hil.bus import BusConfig, interface_exists, kernel_has_can, resolve_backend

    prog = f"hil bench {args.view}"

    def resolve(name: str) -> str:
        return resolve_backend(BusConfig(backend=name))

    if "browser" in args.load and os.environ.get(NETNS_ENV) != "1":
        return _rerun_in_private_netns(args, prog)
    runs = plan_runs(args.bus, args.load, resolve)
    for spec in runs:
        if spec.bus == "socketcan" and not (kernel_has_can() and interface_exists("vcan0")):
            print(f"{prog}: --bus socketcan: this kernel has no CAN or no vcan0 (deploy/vcan-up); use --bus local "
                  "or hub", file=sys.stderr)
            return 2
    if args.hub_port is not None:
        from hil.hub import hub_reachable

        if hub_reachable("127.0.0.1", args.hub_port):
            print(f"{prog}: --hub-port {args.hub_port} is in use; the bench needs a private hub", file=sys.stderr)
            return 2
    if args.channel is not None:
        from hil.localbus import socket_path

        try:
            socket_path(args.channel)
        except ValueError as exc:
            print(f"{prog}: --channel: {exc}", file=sys.stderr)
            return 2
    reference_kind = args.reference
    if reference_kind == "auto":
        reference_kind = "cyclictest" if shutil.which("cyclictest") else "python"
    elif reference_kind == "cyclictest" and not shutil.which("cyclictest"):
        print(f"{prog}: cyclictest is not installed (Debian: apt-get install rt-tests); use --reference python",
              file=sys.stderr)
        return 2
    out = Path(args.out or Path("out") / "bench" / datetime.now().strftime("%Y%m%d-%H%M%S"))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{prog}: --out {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2

    loadavg_start = list(os.getloadavg())
    per_run = args.warmup + args.duration + 2 * (args.pings + PING_WARMUP) * INTERVAL_US / 1e6
    progress = Progress(per_run * len(runs))
    results = []
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        for i, spec in enumerate(runs):
            results.append(run_one(spec, i, args, out, progress, reference_kind))
    except BenchError as exc:
        progress.close()
        print(f"{prog}: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        progress.close()
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    finally:
        progress.close()
        signal.signal(signal.SIGTERM, previous)

    parts_by_label = {}
    for r in results:  # the per-cycle parts again, for the plots only (bench.json holds the statistics)
        from hil.timing import load_timing

        d = out / r["label"]
        _, parts = L.end_to_end(load_timing(d, "plant"), load_timing(d, "controller"),
                                (r["window"]["start_ns"], r["window"]["end_ns"]))
        parts_by_label[r["label"]] = parts
    import platform

    report = {
        "version": 1, "view": args.view, "created": datetime.now().astimezone().isoformat(timespec="seconds"),
        "out": str(out),
        "host": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                 "kernel": platform.release(), "loadavg_start": loadavg_start, "loadavg_end": list(os.getloadavg())},
        "settings": {"duration_s": args.duration, "warmup_s": args.warmup, "interval_ms": INTERVAL_US / 1000,
                     "buses": args.bus, "loads": args.load, "bus_load_pct": args.bus_load_pct,
                     "reference": reference_kind, "pings": args.pings, "strategy": args.strategy,
                     "realtime": not args.no_rt},
        "thresholds": {"mean_period_tolerance": L.MEAN_PERIOD_TOLERANCE, "std_over_period_max": L.STD_OVER_PERIOD_MAX,
                       "e2e_p99_max_ms": L.E2E_P99_MAX_NS / 1e6, "lateness_ratio_max": L.LATENESS_RATIO_MAX,
                       "lateness_floor_ms": L.LATENESS_FLOOR_NS / 1e6,
                       "degraded_cycles_max": "the reference's stall count in the same run",
                       "stall_threshold_ms": L.STALL_NS / 1e6},
        "definitions": L.__doc__,
        "runs": results,
    }
    report["plots"] = write_plots(report, out, parts_by_label)
    (out / "bench.json").write_text(json.dumps(report, indent=1))
    text = summary_text(report, args.view)
    (out / "summary.txt").write_text(text)
    sys.stdout.write(text)
    sys.stdout.flush()
    failed = [(r["label"], c) for r in results for c in r["checks"] if not c["passed"]]
    broken = [(r["label"], k) for r in results for k, ok in r["consistency"].items() if not ok]
    for label, k in broken:
        print(f"{prog}: report inconsistency in {label}: {k}", file=sys.stderr)
    if args.check:
        for label, c in failed:
            print(f"{prog}: check FAILED in {label}: {c['name']}: {c['value']} {c['unit']} (limit {c['limit']})",
                  file=sys.stderr)
        if failed:
            return 1
        print(f"{prog}: every check passed", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------------------- workers
# Run as `python -m hil_cli.bench --worker ROLE ...`, each its own process started and stopped by the runner.
def _stop_flag() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _rt(no_rt: bool, role: str) -> None:
    if no_rt:
        return
    from hil.timing import realtime_setup

    setup = realtime_setup(fifo_priority=FIFO_PRIORITY)
    for notice in setup.notices:
        print(f"{role}: {notice}", file=sys.stderr, flush=True)


def _open(a):
    from hil.bus import BusConfig, open_bus

    return open_bus(BusConfig(backend=a.bus, channel=a.channel, hub_port=a.hub_port, autostart_hub=False))


def _worker_hog(a) -> int:
    print("READY", flush=True)
    x = 0
    while True:  # stopped by SIGTERM (default action)
        x += 1


def _worker_flood(a) -> int:
    """cangen-like: 8-byte frames on 0x700-0x7DF, paced to `--pct` of 500 kbit/s (worst-case frame length)."""
    import can

    from hil.bus import send_burst

    stop = _stop_flag()
    rate = a.pct / 100.0 * L.BITRATE_BPS / L.frame_bits_worst(8)
    sent = dropped = 0
    with _open(a) as h:
        print("READY", flush=True)
        t0 = time.monotonic()
        try:
            while not stop.is_set():
                due = int((time.monotonic() - t0) * rate) - sent - dropped
                if due > 0.05 * rate + 10:  # more than 50 ms behind (a stall): drop the backlog, as cangen does
                    dropped += due
                    due = 0
                if due > 0:
                    msgs = [can.Message(arbitration_id=FLOOD_IDS[(sent + k) % len(FLOOD_IDS)],
                                        data=(sent + k).to_bytes(8, "little"), is_extended_id=False)
                            for k in range(due)]
                    send_burst(h.bus, msgs)
                    sent += due
                stop.wait(0.001)
        except Exception as exc:  # the bus went away under us: report what was sent
            print(f"flood: {exc}", file=sys.stderr, flush=True)
        duration = time.monotonic() - t0
    print(json.dumps({"frames": sent, "dropped_backlog": dropped, "duration_s": round(duration, 6),
                      "rate_fps": round(sent / duration, 3) if duration > 0 else 0.0,
                      "achieved_pct": round(100.0 * sent * L.frame_bits_worst(8) / (L.BITRATE_BPS * duration), 4)
                      if duration > 0 else 0.0}), flush=True)
    return 0


def _worker_echo(a) -> int:
    """Answers each ping (a frame on 0x12F) with data[0] frames on the controller's IDs, CTRL_STATUS last."""
    import can

    from hil.bus import send_burst

    stop = _stop_flag()
    _rt(a.no_rt, "echo")
    with _open(a) as h:
        print("READY", flush=True)
        while not stop.is_set():
            msg = h.bus.recv(0.2)
            if msg is None or msg.arbitration_id != PING_OUT_IDS[-1]:
                continue
            data = bytes(msg.data)
            if data[1] == 0xFF:
                break
            n_back = max(1, min(data[0], len(PING_BACK_IDS)))
            send_burst(h.bus, [can.Message(arbitration_id=i, data=data, is_extended_id=False)
                               for i in PING_BACK_IDS[-n_back:]])
    return 0


def _worker_ping(a) -> int:
    """`--n` round trips per burst shape (1 out / 1 back, 7 out / 4 back), one every 10 ms on absolute
    deadlines, after PING_WARMUP unrecorded ones; prints the round trips (ns) as JSON."""
    import can

    from hil.bus import send_burst

    _rt(a.no_rt, "ping")
    result = {"lost": 0}
    period = INTERVAL_US * 1000
    with _open(a) as h:
        bus = h.bus
        for name, n_out, n_back in (("1x1", 1, 1), ("7x4", len(PING_OUT_IDS), len(PING_BACK_IDS))):
            rtts = []
            next_t = time.monotonic_ns() + period
            for i in range(PING_WARMUP + a.n):
                wait = next_t - time.monotonic_ns()
                if wait > 0:
                    time.sleep(wait / 1e9)
                next_t += period
                seq = i.to_bytes(4, "little")
                data = bytes([n_back, 0]) + seq + b"\0\0"
                msgs = [can.Message(arbitration_id=fid, data=data, is_extended_id=False)
                        for fid in PING_OUT_IDS[-n_out:]]
                t0 = time.monotonic_ns()
                send_burst(bus, msgs)
                end = t0 + 1_000_000_000
                rtt = None
                while (left := end - time.monotonic_ns()) > 0:
                    msg = bus.recv(left / 1e9)
                    if msg is not None and msg.arbitration_id == PING_BACK_IDS[-1] and bytes(msg.data)[2:6] == seq:
                        rtt = time.monotonic_ns() - t0
                        break
                if rtt is None:
                    result["lost"] += 1
                elif i >= PING_WARMUP:
                    rtts.append(rtt)
            result[f"rtt_{name}_ns"] = rtts
        send_burst(bus, [can.Message(arbitration_id=PING_OUT_IDS[-1], data=bytes([1, 0xFF, 0, 0, 0, 0, 0, 0]),
                                     is_extended_id=False)])
    print(json.dumps(result), flush=True)
    return 0


def _worker_pyref(a) -> int:
    """The Python reference loop: absolute deadlines every `--interval-us`, sleep, wake-up lateness (ns); like
    cyclictest, the periods a stall swallowed are skipped. Writes the lateness values as a JSON list."""
    _rt(a.no_rt, "pyref")
    import gc

    period = a.interval_us * 1000
    lat = []
    gc.disable()
    start = time.monotonic_ns()
    next_t = start + period
    now = start
    for _ in range(a.n):
        wait = next_t - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        now = time.monotonic_ns()
        lat.append(now - next_t)
        next_t += period
        if now >= next_t:
            next_t += ((now - next_t) // period + 1) * period
    # The loop's own window: the runner measures the stack over it (the interpreter's start-up is not in it).
    Path(a.out).write_text(json.dumps({"start_ns": start, "end_ns": now, "lateness_ns": lat}))
    print(json.dumps({"samples": len(lat)}), flush=True)
    return 0


def _worker_browser(a) -> int:
    """Headless Chromium on the dashboard's page until stopped; prints READY once live telemetry is drawn, and at
    the end how often the page rendered (requestAnimationFrame per second), so an idle tab cannot pass for load."""
    import tempfile

    from playwright.sync_api import sync_playwright

    stop = _stop_flag()
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                    args=list(CHROMIUM_FLAGS), viewport={"width": 1500, "height": 950})
        page = ctx.new_page()
        page.goto(a.url, wait_until="domcontentloaded")
        page.wait_for_selector("canvas", timeout=90_000)
        page.wait_for_function("document.querySelector('#hil-status') !== null", timeout=90_000)
        page.evaluate("window.__hilFrames = 0; (function f() { window.__hilFrames++; requestAnimationFrame(f); })()")
        t0 = time.monotonic()
        print("READY", flush=True)
        while not stop.is_set():
            page.wait_for_timeout(200)
        frames = page.evaluate("window.__hilFrames")
        elapsed = time.monotonic() - t0
        ctx.close()
    print(json.dumps({"frames": frames, "seconds": round(elapsed, 3),
                      "fps": round(frames / elapsed, 2) if elapsed > 0 else 0.0}), flush=True)
    return 0


WORKERS = {"browser": _worker_browser, "hog": _worker_hog, "flood": _worker_flood, "echo": _worker_echo,
           "ping": _worker_ping, "pyref": _worker_pyref}


def worker_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil_cli.bench", description="hil bench's helper processes.")
    p.add_argument("--worker", required=True, choices=sorted(WORKERS))
    p.add_argument("--bus", default="local")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--hub-port", type=int, default=54701)
    p.add_argument("--pct", type=float, default=50.0)
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--interval-us", type=int, default=INTERVAL_US)
    p.add_argument("--out")
    p.add_argument("--url")
    p.add_argument("--no-rt", action="store_true")
    a = p.parse_args(argv)
    return WORKERS[a.worker](a)


if __name__ == "__main__":
    sys.exit(worker_main())
