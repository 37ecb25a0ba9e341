"""Real-time pass rate with a browser attached: N runs of `hil up`'s default manoeuvre (HDLC, ISO 3888-1,
90 km/h, mu 0.85, the proposed controller) in real time, with headless Debian Chromium viewing the dashboard.

Reference, same run: the same manoeuvre in lockstep in this process (deterministic; what the real-time loop must
reproduce), and cyclictest at 10 ms over the whole window (its stalls: samples more than 5 ms late, i.e. what the
machine itself did to any real-time loop meanwhile). Per run it prints the verdict and the controller's degraded
and held cycles (from its 1 Hz health); at the end the pass count, the ratio to the lockstep verdict, and the
stall count beside the degraded total.

The whole benchmark runs in a private network namespace (`unshare -n`, loopback only), as the rules want of
Chromium; it re-executes itself there.

    .venv/bin/python benchmarks/bench_realtime_passrate.py [--runs 20] [--no-browser] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.core.run_line import RUN_LINE  # noqa: E402
from hil.supervise import Supervisor, free_port  # noqa: E402
from rig.bench.plan import worker_argv  # noqa: E402
from rig.browser import NETNS_ENV, browser_missing, private_netns_argv, private_netns_env  # noqa: E402

RUN_S = 12.0  # generous: an HDLC run at 90 km/h takes about 7 s, then the plant pauses and starts the next


def lockstep_verdict() -> str:
    from evaluation.runner import RunConfig, run_in_process

    result = run_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=90.0, mu=0.85, strategy="proposed"))
    return "passed" if result.passed else f"{result.cone_strikes} cone strikes"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="real-time runs to count (default 20)")
    ap.add_argument("--no-browser", action="store_true", help="the same without the browser (a comparison)")
    ap.add_argument("--bus", default="auto", help="bus backend of `hil up` (default auto: its default)")
    ap.add_argument("--json", metavar="FILE", help="also write the results here")
    args = ap.parse_args()
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    if os.environ.get(NETNS_ENV) != "1":
        why = None if args.no_browser else browser_missing()
        if why:
            print(f"bench_realtime_passrate: {why}", file=sys.stderr)
            return 2
        return subprocess.call(private_netns_argv([sys.executable, *sys.argv]), env=private_netns_env())

    from hil.latency import cyclictest_histogram
    from hil.telemetry import payloads as p
    from hil.telemetry.publisher import TelemetrySubscriber
    from hil.telemetry.session import free_base_port, open_session
    from hil.telemetry.topics import EVENTS, HEALTH

    print("lockstep reference run ...", flush=True)
    reference = lockstep_verdict()
    print(f"lockstep: {reference}", flush=True)

    os.environ["HIL_ZENOH_BASE_PORT"] = str(free_base_port())
    dash_port = free_port()
    procs = Supervisor()
    window_s = args.runs * RUN_S + 60
    tmp = Path(tempfile.mkdtemp(prefix="passrate-"))
    results: list[dict] = []
    session = None
    try:
        stack = procs.start("stack", [sys.executable, "-m", "hil_cli", "up", "--bus", args.bus, "--port",
                                      str(dash_port), "--channel", f"passrate-{os.getpid()}"],
                            env=dict(os.environ, HIL_UP_VERBOSE="1"), lifeline=False)
        if not stack.wait_line("Ctrl-C stops", 120):
            print("the stack did not come up:\n" + stack.tail(), file=sys.stderr)
            return 3
        backend = next((line for line in stack.lines if "bus" in line.lower()), "")
        if not args.no_browser:
            browser = procs.start("browser", worker_argv("browser", "--url", f"http://127.0.0.1:{dash_port}/"),
                                  lifeline=False)
            if not browser.wait_line("READY", 120):
                print("the browser did not show the dashboard:\n" + browser.tail(), file=sys.stderr)
                return 3
        cyclic = None
        if shutil.which("cyclictest"):
            cyclic = procs.start("cyclictest", ["cyclictest", "-i", "10000", "-p", "10", "-m", "-t", "1", "-q",
                                                "-h", "20000", "-D", f"{window_s:.0f}", f"--json={tmp / 'c.json'}"],
                                 lifeline=False)
        session = open_session("recorder")
        events = TelemetrySubscriber(session, EVENTS, service="*")
        health = TelemetrySubscriber(session, HEALTH, service="*")
        first_run: int | None = None
        ctrl: p.Health | None = None
        at_start: dict[int, p.Health | None] = {}
        deadline = time.monotonic() + window_s
        while len(results) < args.runs and time.monotonic() < deadline:
            time.sleep(0.2)
            for r in health.drain():
                if r.payload.service == "controller":
                    ctrl = r.payload
            for r in events.drain():
                e = r.payload
                if e.code == "run_start":
                    run_id = int(e.message.split(":")[0].split()[1])
                    if first_run is None:
                        first_run = run_id  # the first run that starts with the browser attached
                    at_start[run_id] = ctrl
                elif e.code == "run_end" and (m := RUN_LINE.fullmatch(e.message)):
                    run_id = int(m["run"])
                    if first_run is None or run_id < first_run:
                        continue
                    before = at_start.get(run_id)
                    row = {"run": run_id, "verdict": m["verdict"], "passed": m["verdict"] == "passed",
                           "degraded": None if before is None or ctrl is None
                           else ctrl.degraded_cycles - before.degraded_cycles,
                           "held": None if before is None or ctrl is None else ctrl.held_cycles - before.held_cycles}
                    results.append(row)
                    print(f"run {len(results):2d}/{args.runs}: {row['verdict']:<16} degraded {row['degraded']} "
                          f"held {row['held']} (health is 1 Hz: a run's counts may include a second of the next)",
                          flush=True)
        stalls = None
        if cyclic is not None:
            cyclic.stop(signal.SIGINT, timeout_s=15)
            path = tmp / "c.json"
            if path.exists():
                rep = cyclictest_histogram(json.loads(path.read_text()))
                stalls = {"cycles": rep["cycles"], "stalls_over_5ms": rep["over_stall_threshold"],
                          "max_us": rep["max_us"]}
        degraded_total = None if ctrl is None else ctrl.degraded_cycles
        passed = sum(r["passed"] for r in results)
        out = {"runs": results, "passed": passed, "counted": len(results), "lockstep_reference": reference,
               "browser": not args.no_browser, "backend_line": backend, "cyclictest": stalls,
               "controller_degraded_since_start": degraded_total,
               "ratio_to_lockstep": (passed / len(results)) / (1.0 if reference == "passed" else float("nan"))
               if results else None}
        print(f"\npassed {passed} of {len(results)} real-time runs ({'with' if out['browser'] else 'without'} a "
              f"browser); lockstep reference: {reference}; ratio {out['ratio_to_lockstep']}")
        if stalls:
            print(f"cyclictest in the same window: {stalls['stalls_over_5ms']} stalls > 5 ms in {stalls['cycles']} "
                  f"cycles (max {stalls['max_us'] / 1000:.1f} ms); controller degraded cycles since start: "
                  f"{degraded_total}")
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1))
        return 0 if len(results) == args.runs else 1
    finally:
        if session is not None:
            session.close()
        procs.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    threading.current_thread().name = "bench"
    sys.exit(main())
