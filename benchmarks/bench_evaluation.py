"""Benchmark of closed-loop evaluation runs: simulated seconds per wall second.

Measured in the same run:
* reference: the plant node alone in-process (sensor frames encoded every 10 ms, no controller, so the plant
  runs its safe pass-through: driver steer straight through, zero torque);
* in-process: `run_in_process` (plant node + controller node exchanging encoded frames in one loop);
* service pair: `run_service_pair` in lockstep over the loopback hub (a hub on a free port started here), i.e.
  two processes and a bus.
Targets: in-process ≥ 20× real time, service pair ≥ 10×. Prints each figure and its ratio to the reference.
With --profile, the plant and controller processes of one service-pair run are run under cProfile and the top
functions by cumulative time are printed (where the time goes in the lockstep exchange).

Run: .venv/bin/python benchmarks/bench_evaluation.py [--manoeuvre hdlc] [--speed 60] [--repeat 2] [--profile]
"""

from __future__ import annotations

import argparse
import pstats
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.runner import RunConfig, make_plant, run_in_process, start_plant  # noqa: E402
from hil.contract import load_codec  # noqa: E402
from plant_svc.node import PlantNode  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def plant_alone(config: RunConfig) -> tuple[float, float]:
    node = PlantNode(make_plant(config), load_codec())
    start_plant(node, config)
    t0 = time.perf_counter()
    while not node.finished:
        node.sensor_frames()
        node.advance()
    return node.plant.t_s, time.perf_counter() - t0


def in_process(config: RunConfig) -> tuple[float, float]:
    t0 = time.perf_counter()
    r = run_in_process(config)
    return float(r.log["t_s"][-1]), time.perf_counter() - t0


def start_hub(port: int) -> subprocess.Popen:
    from hil.hub import hub_reachable

    proc = subprocess.Popen([sys.executable, "-m", "hil.hub", "--port", str(port)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not hub_reachable("127.0.0.1", port):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("the hub did not come up")
        time.sleep(0.05)
    return proc


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def service_pair(config: RunConfig, port: int) -> tuple[float, float]:
    from evaluation.service_pair import run_service_pair
    from hil.bus import BusConfig

    t0 = time.perf_counter()
    r = run_service_pair(config, bus=BusConfig(backend="hub", hub_port=port, autostart_hub=False))
    return float(r.log["t_s"][-1]), time.perf_counter() - t0


def profile_pair(config: RunConfig, port: int, top: int) -> None:
    """One lockstep service-pair run with both processes under cProfile (same argv as run_service_pair)."""
    from evaluation.service_pair import _controller_argv, _plant_argv

    common = ["--bus", "hub", "--channel", "vcan0", "--hub-host", "127.0.0.1", "--hub-port", str(port),
              "--no-autostart-hub"]
    with tempfile.TemporaryDirectory(prefix="hil-prof-") as tmp:
        out = Path(tmp)
        cprof, pprof = out / "controller.prof", out / "plant.prof"
        ctrl = subprocess.Popen([sys.executable, "-m", "cProfile", "-o", str(cprof), "-m", "controller_svc",
                                 *_controller_argv(config, out, True), *common], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            if ctrl.stdout.readline().strip() != "READY":
                raise RuntimeError(f"controller did not start: {ctrl.stderr.read()[-1500:]}")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "cProfile", "-o", str(pprof), "-m", "plant_svc",
                            *_plant_argv(config, out, True), *common], cwd=ROOT, check=True, capture_output=True)
            wall = time.perf_counter() - t0
        finally:
            # SIGINT lets cProfile write its file; terminate only if it does not exit.
            ctrl.send_signal(2)
            try:
                ctrl.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                ctrl.kill()
                ctrl.communicate()
        print(f"\nprofiled lockstep run: {wall:.2f} s wall (profiler overhead included)")
        for name, path in (("plant process", pprof), ("controller process", cprof)):
            if not path.exists():
                print(f"({name}: no profile written)")
                continue
            print(f"\n--- {name}: top {top} by cumulative time ---")
            pstats.Stats(str(path)).sort_stats("cumulative").print_stats(top)
            print(f"--- {name}: top {top} by own time ---")
            pstats.Stats(str(path)).sort_stats("tottime").print_stats(top)


def best(fn, config, repeat, *args) -> tuple[float, float]:
    runs = [fn(config, *args) for _ in range(repeat)]
    sim, wall = min(runs, key=lambda sw: sw[1])
    return sim, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manoeuvre", default="hdlc")
    ap.add_argument("--speed", type=float, default=60.0)
    ap.add_argument("--strategy", default="proposed")
    ap.add_argument("--repeat", type=int, default=2, help="best of N (default 2)")
    ap.add_argument("--profile", action="store_true", help="also profile one service-pair run")
    ap.add_argument("--top", type=int, default=18)
    a = ap.parse_args()
    config = RunConfig(manoeuvre=a.manoeuvre, speed_kmh=a.speed, strategy=a.strategy, seed=0)
    in_process(config)  # warm imports and caches
    ref_sim, ref_wall = best(plant_alone, config, a.repeat)
    ip_sim, ip_wall = best(in_process, config, a.repeat)
    port = free_port()
    hub = start_hub(port)
    try:
        sp_sim, sp_wall = best(service_pair, config, a.repeat, port)
        if a.profile:
            profile_pair(config, port, a.top)
    finally:
        stop(hub)
    ref = ref_sim / ref_wall
    print(f"\n{a.manoeuvre} {a.speed:g} km/h, {a.strategy}, best of {a.repeat}")
    print(f"{'mode':34s} {'sim s':>7s} {'wall s':>7s} {'x real time':>12s} {'/ reference':>12s}  target")
    for name, sim, wall, target in (("reference: plant node alone", ref_sim, ref_wall, None),
                                    ("in-process closed loop", ip_sim, ip_wall, 20.0),
                                    ("service pair, lockstep over hub", sp_sim, sp_wall, 10.0)):
        rt = sim / wall
        verdict = "" if target is None else (f">= {target:g}x: " + ("met" if rt >= target else "NOT met"))
        print(f"{name:34s} {sim:7.2f} {wall:7.2f} {rt:12.1f} {rt / ref:12.3f}  {verdict}")


if __name__ == "__main__":
    main()
