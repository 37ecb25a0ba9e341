"""The bench's runner: per run, the real stack (`hil up --no-dashboard`, or with the dashboard under the browser
load) on a private bus and private Zenoh ports, the loads, the reference loop in the stack's window, then the
stack stopped (its services write their stage timestamps) and the bare transport round trip on a private bus of
the same backend. Every process is started and stopped by PID (hil.supervise), however the run ends.

Exit status of `run`: 0 done (and with `check` every threshold held), 1 a threshold failed (`check`), 2 the
settings cannot run here, 3 the bench could not run (the stack or the reference did not start)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

from hil import busctl, supervise
from hil import latency as L
from hil.bus import BusConfig, HubProcess, LocalBrokerProcess, interface_exists, kernel_has_can, resolve_backend
from hil.hub import hub_reachable
from hil.localbus import broker_reachable, socket_path
from rig import browser
from rig.bench import analysis, report
from rig.bench.plan import (
    DAQ_MAX_SIGNALS,
    INTERVAL_US,
    PING_WARMUP,
    STACK_READY,
    TAIL_MARGIN_S,
    BenchError,
    RunSpec,
    Settings,
    bus_options,
    min_bitrate_bps,
    plan_runs,
    reference_argv,
    run_seconds,
    stall_sampler_argv,
    timed,
    worker_argv,
)

_STATS_LINE = re.compile(r"^\[(plant|controller)\] \{")


class Progress:
    """A rich progress bar on stderr when it is a terminal, else one line per phase."""

    def __init__(self, total_s: float):
        self.bar = None
        if sys.stderr.isatty():
            from rich.console import Console  # why: start-up time (rich only on a terminal)
            from rich.progress import BarColumn, TextColumn, TimeRemainingColumn  # why: as above
            from rich.progress import Progress as RichProgress  # why: as above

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


def _start_ready(sup: supervise.Supervisor, name: str, argv: list[str], what: str, timeout_s: float = 30,
                 tick=None) -> supervise.Child:
    """A bench process (no lifeline: stdin is /dev/null, as for any command) once it printed READY."""
    child = sup.start(name, argv, lifeline=False)
    if child.wait_line("READY", timeout_s, tick=tick) is None:
        raise BenchError(f"{what} did not start:\n" + child.tail())
    return child


def _last_json(child: supervise.Child):
    return next((json.loads(x) for x in reversed(child.lines) if x.startswith("{")), None)


# --------------------------------------------------------------------------------------------------- pings
def ping(spec: RunSpec, s: Settings, run_dir: Path, progress: Progress) -> dict:
    """The bare transport round trip on a private bus of the same backend (with the run's load)."""
    broker = None
    channel, port = "vcan0", supervise.free_port()
    if spec.bus == "hub":
        broker = HubProcess("127.0.0.1", port)
    elif spec.bus == "local":
        channel = f"{s.channel_prefix}-ping-{os.getpid()}"
        broker = LocalBrokerProcess(channel, bitrate_bps=s.bitrate)
    opts = bus_options(spec.bus, channel, port, s.bitrate)
    rt = ["--no-rt"] if s.no_rt else []
    sup = supervise.Supervisor()
    try:
        if "bus" in spec.loads:
            _start_ready(sup, "ping-flood", worker_argv("flood", *opts, "--pct", str(s.bus_load_pct)),
                         "the ping bus's flood")
        if "babble" in spec.loads:
            _start_ready(sup, "ping-babble", worker_argv("babble", *opts), "the ping bus's babbler")
        _start_ready(sup, "echo", worker_argv("echo", *opts, *rt), "the ping echo")
        pinger = sup.start("ping", worker_argv("ping", *opts, "--n", str(s.pings), *rt), lifeline=False)
        deadline = time.monotonic() + 2 * (s.pings + PING_WARMUP) * 0.01 * 2 + 60
        while pinger.wait(0.1) is None and time.monotonic() < deadline:
            progress.tick()
        if pinger.alive:
            raise BenchError("the ping did not finish")
        pinger.reap(0)   # its last lines read
        result = _last_json(pinger)
        if result is None:
            raise BenchError("the ping printed no result:\n" + pinger.tail())
    finally:
        sup.stop_all()
        if broker is not None:
            broker.close()
    (run_dir / "transport.json").write_text(json.dumps(result))
    return {"backend": spec.bus, "pings": s.pings, "spacing_ms": INTERVAL_US / 1000,
            "private_bus": True, "realtime": not s.no_rt,
            "bitrate_bps": s.bitrate if spec.bus == "local" else None,
            "rtt_1x1_ms": L.stats_ms(result["rtt_1x1_ns"]), "rtt_7x4_ms": L.stats_ms(result["rtt_7x4_ns"]),
            "lost": result["lost"]}


# ------------------------------------------------------------------------------------------------- one run
def _private_bus(spec: RunSpec, index: int, s: Settings) -> tuple[str, int]:
    """The run's own channel (local bus) and hub port, refused when something already answers there."""
    channel, hub_port = "vcan0", s.hub_port or supervise.free_port()
    if spec.bus == "local":
        channel = f"{s.channel_prefix}-{index}"
        if broker_reachable(channel):
            raise BenchError(f"a local bus broker already answers on channel {channel!r}; pick another --channel")
    if spec.bus == "hub" and hub_reachable("127.0.0.1", hub_port):
        raise BenchError(f"something already listens on the hub port {hub_port}; pick a free --hub-port")
    return channel, hub_port


def _start_stack(spec: RunSpec, s: Settings, sup: supervise.Supervisor, opts: list[str], env: dict,
                 run_dir: Path, progress: Progress) -> tuple[supervise.Child, list[str], dict]:
    """`hil up` on the run's bus, then its loads; returns (the stack, its kept lines, the loads by name)."""
    progress.phase(f"{spec.label}: starting the stack")
    dash_port = supervise.free_port()
    dashboard = ["--port", str(dash_port)] if "browser" in spec.loads else ["--no-dashboard"]
    keep: list[str] = []   # lines worth keeping whole (real-time set-up, stats)

    def keep_line(line: str) -> None:
        if "real time" in line or "not permitted" in line or _STATS_LINE.match(line):
            keep.append(line)

    stack = sup.start("stack", [sys.executable, "-m", "hil_cli", "up", *dashboard, *opts, "--strategy", s.strategy,
                                "--duration", f"{s.warmup + s.duration + 300:g}", "--timing-out", str(run_dir),
                                *(["--no-rt"] if s.no_rt else [])], env=env, lifeline=False, on_line=keep_line)
    if stack.wait_line(STACK_READY, 180) is None:
        raise BenchError(f"{spec.label}: the stack did not come up:\n{stack.tail()}")
    loads = {}
    if "cpu" in spec.loads:
        progress.phase(f"{spec.label}: starting {os.cpu_count()} CPU hogs")
        hogs = [sup.start(f"hog{k}", worker_argv("hog"), lifeline=False) for k in range(os.cpu_count() or 1)]
        for h in hogs:
            if h.wait_line("READY", 30) is None:
                raise BenchError("a CPU hog did not start:\n" + h.tail())
    if "browser" in spec.loads:
        progress.phase(f"{spec.label}: attaching headless Chromium to the dashboard")
        loads["browser"] = _start_ready(sup, "browser", worker_argv("browser", "--url",
                                                                    f"http://127.0.0.1:{dash_port}/"),
                                        "the browser", 120, tick=progress.tick)
    if "bus" in spec.loads:
        progress.phase(f"{spec.label}: starting the bus flood ({s.bus_load_pct:g} %)")
        loads["flood"] = _start_ready(sup, "flood", worker_argv("flood", *opts, "--pct", str(s.bus_load_pct)),
                                      "the bus flood")
    if "daq" in spec.loads:
        progress.phase(f"{spec.label}: starting a pyxcp DAQ list at the controller's bus budget")
        loads["daq"] = _start_ready(sup, "daq", worker_argv("daq", *opts, "--n", str(DAQ_MAX_SIGNALS)),
                                    "the pyxcp DAQ master", 120, tick=progress.tick)
    if "babble" in spec.loads:
        progress.phase(f"{spec.label}: starting the duty-cycled babbler")
        loads["babble"] = _start_ready(sup, "babble", worker_argv("babble", *opts), "the babbler")
    return stack, keep, loads


def _measure(spec: RunSpec, s: Settings, sup: supervise.Supervisor, run_dir: Path, progress: Progress,
             reference_kind: str, info: dict) -> tuple[int, int]:
    """The reference loop over the window; returns the window (monotonic ns)."""
    progress.phase(f"{spec.label}: measuring {s.duration:g} s beside {reference_kind}")
    n_samples = max(1, round(s.duration * 1e6 / INTERVAL_US))
    ref_json, ref_out = run_dir / "cyclictest.json", run_dir / "reference_samples.json"
    ref_txt = (run_dir / "cyclictest.txt").open("w") if reference_kind == "cyclictest" else None
    try:
        t_start = time.monotonic_ns()
        ref_argv = reference_argv(reference_kind, n_samples, ref_json, ref_out, s.no_rt)
        info["reference_command"] = " ".join(Path(ref_argv[0]).name if k == 0 else x for k, x in enumerate(ref_argv))
        info["reference_expected_samples"] = n_samples
        sampler = None
        if reference_kind == "cyclictest":
            sampler_argv = stall_sampler_argv(s.duration, run_dir / "stall_sampler.json", s.no_rt)
            info["stall_sampler_command"] = " ".join([Path(sampler_argv[0]).name, *sampler_argv[1:]])
            sampler = sup.start("stall-sampler", sampler_argv, lifeline=False)
        ref = sup.start("reference", ref_argv, lifeline=False, stdout=ref_txt or supervise.LINES)
        deadline = time.monotonic() + 2 * s.duration + 60
        # wait() returns as soon as it exits: the window's end is stamped right after
        while ref.wait(0.05) is None and time.monotonic() < deadline:
            progress.tick()
        t_end = time.monotonic_ns()
        while sampler is not None and sampler.wait(0.05) is None and time.monotonic() < deadline:
            progress.tick()
    finally:
        if ref_txt is not None:
            ref_txt.close()
    for what, child in (("the reference", ref), ("the stall sampler", sampler)):
        if child is None:
            continue
        if child.alive:
            raise BenchError(f"{spec.label}: {what} did not finish in time")
        child.reap(0)
        if child.returncode != 0:
            raise BenchError(f"{spec.label}: {what} exited with {child.returncode}:\n{child.tail()}")
    if reference_kind == "python":  # its window, not the interpreter's start-up before it
        own = json.loads(ref_out.read_text())
        t_start, t_end = own["start_ns"], own["end_ns"]
    return t_start, t_end


def run_one(spec: RunSpec, index: int, s: Settings, out: Path, progress: Progress, reference_kind: str) -> dict:
    """One run of the plan, measured and analysed (rig.bench.analysis)."""
    run_dir = out / spec.label
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in run_dir.glob("timing_*.npz"):
        stale.unlink()
    channel, hub_port = _private_bus(spec, index, s)
    try:
        zenoh_base = supervise.free_port_range(4)
    except supervise.PortError:
        raise BenchError("no free range of loopback ports for Zenoh") from None
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(zenoh_base), HIL_UP_VERBOSE="1")
    opts = bus_options(spec.bus, channel, hub_port, s.bitrate)
    wire_time = timed(spec.bus, s.bitrate)
    sup = supervise.Supervisor()
    info: dict = {"label": spec.label, "bus": spec.bus, "requested_bus": spec.requested, "load": list(spec.loads),
                  "channel": channel if spec.bus != "hub" else None,
                  "hub_port": hub_port if spec.bus == "hub" else None,
                  "zenoh_base_port": zenoh_base, "loadavg_start": list(os.getloadavg()),
                  "bitrate_bps": s.bitrate if spec.bus == "local" else None}
    flood_stats = trace = None
    try:
        stack, keep, loads = _start_stack(spec, s, sup, opts, env, run_dir, progress)
        progress.phase(f"{spec.label}: warm-up {s.warmup:g} s")
        progress.start_timed()
        _wait(s.warmup, progress)
        if not stack.alive:
            raise BenchError(f"{spec.label}: the stack stopped during the warm-up:\n{stack.tail()}")
        if wire_time:
            _bus_request(busctl.trace, channel, spec, start=True)
        t_start, t_end = _measure(spec, s, sup, run_dir, progress, reference_kind, info)
        if not stack.alive:
            raise BenchError(f"{spec.label}: the stack stopped during the window:\n{stack.tail()}")
        # A margin of cycles after the window, so that stopping the stack cuts no answer to a cycle inside it.
        _wait(TAIL_MARGIN_S, progress)
        if wire_time:
            trace = _bus_request(busctl.trace, channel, spec, stop=True)
            analysis.save_trace(trace, run_dir / "wire_trace.npz")
        if "flood" in loads:
            loads["flood"].stop(timeout_s=15)
            flood_stats = _last_json(loads["flood"])
        for name in ("daq", "babble"):
            if name in loads:
                loads[name].stop(timeout_s=30)
                info[name] = _last_json(loads[name])
        if "browser" in loads:
            loads["browser"].stop(timeout_s=15)
            info["browser"] = _last_json(loads["browser"])
        progress.phase(f"{spec.label}: stopping the stack")
        info["stack_exit"] = stack.stop(signal.SIGINT, timeout_s=90)
        info["stack_lines"] = keep[-20:]
        missing = [r for r in ("plant", "controller") if not (run_dir / f"timing_{r}.npz").exists()]
        if missing:
            raise BenchError(f"{spec.label}: no timing file from {', '.join(missing)}:\n{stack.tail()}")
        progress.phase(f"{spec.label}: bare transport round trip ({s.pings} pings)")
        transport = ping(spec, s, run_dir, progress)
        progress.end_timed()
    finally:
        sup.stop_all()
        progress.end_timed()
    info["loadavg_end"] = list(os.getloadavg())
    info["window"] = {"start_ns": t_start, "end_ns": t_end, "duration_s": round((t_end - t_start) / 1e9, 6)}
    return analysis.analyse(spec, info, run_dir, reference_kind, transport, flood_stats, s.bus_load_pct, trace)


def _bus_request(fn, channel: str, spec: RunSpec, **args) -> dict:
    """A request to the stack's broker (hil.busctl); its refusal ends the bench (exit 3)."""
    try:
        return fn(channel, **args)
    except busctl.BusCtlError as exc:
        raise BenchError(f"{spec.label}: the bus broker's control socket: {exc}") from None


# ------------------------------------------------------------------------------------------------ the bench
def _rerun_in_private_netns(s: Settings, prog: str) -> int:
    """The same command inside `unshare -n` with only loopback up: Chromium never sees a real network."""
    why = browser.browser_missing()
    if why:
        print(f"{prog}: --load browser: {why}", file=sys.stderr)
        return 2
    if s.argv is None:
        print(f"{prog}: --load browser needs the command line (run it through `hil bench`)", file=sys.stderr)
        return 2
    print(f"{prog}: --load browser: running the bench in a private network namespace", file=sys.stderr, flush=True)
    try:
        return subprocess.call(browser.private_netns_argv([sys.executable, "-m", "hil_cli", *s.argv]),
                               env=browser.private_netns_env())
    except KeyboardInterrupt:
        return 130


def _refused(s: Settings, prog: str, runs: list[RunSpec]) -> str | None:
    """Why these settings cannot run here (exit 2), or None."""
    for spec in runs:
        if spec.bus == "socketcan" and not (kernel_has_can() and interface_exists("vcan0")):
            return ("--bus socketcan: this kernel has no CAN or no vcan0 (deploy/vcan-up); use --bus local "
                    "or hub")
    if s.hub_port is not None and hub_reachable("127.0.0.1", s.hub_port):
        return f"--hub-port {s.hub_port} is in use; the bench needs a private hub"
    if s.channel is not None:
        try:
            socket_path(s.channel)
        except ValueError as exc:
            return f"--channel: {exc}"
    if s.reference == "cyclictest" and not shutil.which("cyclictest"):
        return "cyclictest is not installed (Debian: apt-get install rt-tests); use --reference python"
    least = min_bitrate_bps(L.frame_bits_worst(8))
    if 0 < s.bitrate < least and any(spec.bus == "local" for spec in runs):
        return (f"--bitrate {s.bitrate}: the contract's 11 frames take up to {least * INTERVAL_US // 1_000_000} "
                f"bits every 10 ms, so the bus needs at least {least} bit/s (0: the instant bus)")
    if "daq" in s.load and any(spec.bus == "hub" for spec in runs):
        return ("--load daq: pyxcp's python-can transport does not connect to the hub (its 'remote' bus fails with "
                "ENOTCONN when pyxcp opens it); use --bus local or socketcan")
    if "babble" in s.load and not all(timed(spec.bus, s.bitrate) for spec in runs):
        return ("--load babble: the babble is the timed local bus's fault; use --bus local with --bitrate above 0 "
                "(vcan, the hub and the instant bus have no wire to babble on)")
    return None


def _interrupt(*_) -> None:
    raise KeyboardInterrupt  # SIGTERM: stop like Ctrl-C, through every finally


def _run_all(runs: list[RunSpec], s: Settings, out: Path, reference_kind: str, prog: str) -> list[dict] | int:
    """Every run in turn; the results, or the exit code when the bench could not run or was interrupted."""
    progress = Progress(run_seconds(s) * len(runs))
    results = []
    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        for i, spec in enumerate(runs):
            results.append(run_one(spec, i, s, out, progress, reference_kind))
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
    return results


def _verdict(results: list[dict], s: Settings, prog: str) -> int:
    failed = [(r["label"], c) for r in results for c in r["checks"] if not c["passed"]]
    broken = [(r["label"], k) for r in results for k, ok in r["consistency"].items() if not ok]
    for label, k in broken:
        print(f"{prog}: report inconsistency in {label}: {k}", file=sys.stderr)
    if s.check:
        for label, c in failed:
            print(f"{prog}: check FAILED in {label}: {c['name']}: {c['value']} {c['unit']} (limit {c['limit']})",
                  file=sys.stderr)
        if failed:
            return 1
        print(f"{prog}: every check passed", file=sys.stderr)
    return 0


def run(s: Settings) -> int:
    """The whole bench: every run of the plan, then bench.json, summary.txt (also printed) and the plots."""
    prog = f"hil bench {s.view}"
    if "browser" in s.load and not browser.in_private_netns():
        return _rerun_in_private_netns(s, prog)
    runs = plan_runs(s.bus, s.load, lambda name: resolve_backend(BusConfig(backend=name)))
    why = _refused(s, prog, runs)
    if why:
        print(f"{prog}: {why}", file=sys.stderr)
        return 2
    reference_kind = s.reference
    if reference_kind == "auto":
        reference_kind = "cyclictest" if shutil.which("cyclictest") else "python"
    out = Path(s.out or Path("out") / "bench" / datetime.now().strftime("%Y%m%d-%H%M%S"))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{prog}: --out {out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    loadavg_start = list(os.getloadavg())
    results = _run_all(runs, s, out, reference_kind, prog)
    if isinstance(results, int):
        return results
    doc = analysis.report_doc(s, out, reference_kind, results, loadavg_start)
    doc["plots"] = report.write_plots(doc, out, analysis.latency_parts(results, out))
    (out / "bench.json").write_text(json.dumps(doc, indent=1))
    text = report.summary_text(doc, s.view)
    (out / "summary.txt").write_text(text)
    sys.stdout.write(text)
    sys.stdout.flush()
    return _verdict(results, s, prog)
