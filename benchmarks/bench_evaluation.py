"""Benchmark of closed-loop evaluation runs: simulated seconds per wall second.

Measured in the same run:
* reference: the plant node alone in-process (sensor frames encoded every 10 ms, no controller, so the plant
  runs its safe pass-through: driver steer straight through, zero torque);
* in-process: `run_in_process` (plant node + controller node exchanging encoded frames in one loop);
* service pair, lockstep, on the local bus: a `ServicePair` (a controller process and a plant process kept up
  across runs, as on a HIL bench) on its own local bus; each run is one manoeuvre ordered to the pair, timed
  from the order to the loaded result;
* the same pair with its start-up counted (two Python processes and a broker started for one run);
* the same persistent pair over the loopback hub (python-can-remote), for comparison.
Targets: in-process ≥ 20× real time, service pair (persistent, local bus) ≥ 10×. Prints each figure and its
ratio to the reference. With --profile, one persistent-pair run is repeated with both processes under cProfile
and the top functions by own time are printed.

Run: .venv/bin/python benchmarks/bench_evaluation.py [--manoeuvre hdlc] [--speed 60] [--repeat 3] [--profile]
"""

from __future__ import annotations

import argparse
import pstats
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.runner import RunConfig, make_plant, run_in_process, start_plant  # noqa: E402
from evaluation.service_pair import ServicePair  # noqa: E402
from hil.bus import BusConfig, HubProcess  # noqa: E402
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


def pair_run(pair: ServicePair, config: RunConfig) -> tuple[float, float]:
    t0 = time.perf_counter()
    r = pair.run(config)
    return float(r.log["t_s"][-1]), time.perf_counter() - t0


def cold_pair(config: RunConfig) -> tuple[float, float]:
    t0 = time.perf_counter()
    with ServicePair() as pair:
        r = pair.run(config)
    return float(r.log["t_s"][-1]), time.perf_counter() - t0


def best(fn, repeat, *args) -> tuple[float, float]:
    runs = [fn(*args) for _ in range(repeat)]
    return min(runs, key=lambda sw: sw[1])


class _ProfiledPair(ServicePair):
    def __init__(self, out: Path):
        self._prof_dir = out
        super().__init__()

    def _start(self, name, argv):
        return super()._start(name, ["cProfile", "-o", str(self._prof_dir / f"{name}.prof"), "-m", *argv])


def profile_pair(config: RunConfig, top: int) -> None:
    with tempfile.TemporaryDirectory(prefix="hil-prof-") as tmp:
        out = Path(tmp)
        with _ProfiledPair(out) as pair:
            pair.run(config)
            sim, wall = pair_run(pair, config)
        print(f"\nprofiled persistent-pair run: {wall:.2f} s wall for {sim:.2f} s (profiler overhead included; "
              "the profiles cover both runs and start-up)")
        for name in ("plant", "controller"):
            path = out / f"{name}.prof"
            if not path.exists():
                print(f"({name}: no profile written)")
                continue
            print(f"\n--- {name} process: top {top} by own time ---")
            pstats.Stats(str(path)).sort_stats("tottime").print_stats(top)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manoeuvre", default="hdlc")
    ap.add_argument("--speed", type=float, default=60.0)
    ap.add_argument("--strategy", default="proposed")
    ap.add_argument("--repeat", type=int, default=3, help="best of N (default 3)")
    ap.add_argument("--profile", action="store_true", help="also profile one persistent-pair run")
    ap.add_argument("--top", type=int, default=18)
    a = ap.parse_args()
    config = RunConfig(manoeuvre=a.manoeuvre, speed_kmh=a.speed, strategy=a.strategy, seed=0)
    in_process(config)  # warm imports and caches
    ref_sim, ref_wall = best(plant_alone, a.repeat, config)
    rows = [("reference: plant node alone", ref_sim, ref_wall, None),
            ("in-process closed loop", *best(in_process, a.repeat, config), 20.0)]
    with ServicePair() as pair:
        pair.run(config)  # the first run imports the strategies' code in the services
        rows.append(("service pair, local bus", *best(pair_run, a.repeat, pair, config), 10.0))
    rows.append(("  same, start-up counted", *best(cold_pair, a.repeat, config), None))
    port = free_port()
    hub = HubProcess("127.0.0.1", port)
    try:
        with ServicePair(BusConfig(backend="hub", hub_port=port, autostart_hub=False)) as pair:
            pair.run(config)
            rows.append(("service pair, hub (python-can-remote)", *best(pair_run, a.repeat, pair, config), None))
    finally:
        hub.close()
    if a.profile:
        profile_pair(config, a.top)
    ref = ref_sim / ref_wall
    print(f"\n{a.manoeuvre} {a.speed:g} km/h, {a.strategy}, best of {a.repeat}")
    print(f"{'mode':38s} {'sim s':>7s} {'wall s':>7s} {'x real time':>12s} {'/ reference':>12s}  target")
    for name, sim, wall, target in rows:
        rt = sim / wall
        verdict = "" if target is None else (f">= {target:g}x: " + ("met" if rt >= target else "NOT met"))
        print(f"{name:38s} {sim:7.2f} {wall:7.2f} {rt:12.1f} {rt / ref:12.3f}  {verdict}")


if __name__ == "__main__":
    main()
