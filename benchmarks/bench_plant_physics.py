"""Benchmark of the plant's pure physics core (in-process, no bus).

Prints: the 1 ms physics step cost (p50/p99 µs, Plant.step with actuators, tyres, driver and
referee), the real-time factor of a 10 s slalom with pass-through control and 10 ms sampling,
and the ratio against a reference measured in the same run: a bare 2-DOF bicycle Euler step
written in the same scalar Python style.
Run: .venv/bin/python benchmarks/bench_plant_physics.py
"""

from __future__ import annotations

import gc
import math
import statistics
import time

from plant_svc.core import ActuatorCommands, Plant, PlantParams, get_scenario, passthrough_commands, simulate


def bicycle_reference(n: int) -> list[int]:
    m, a, b, iz, kf, kr, v, dt = 1830.0, 1.4, 1.65, 3234.0, -127800.0, -109200.0, 25.0, 0.001
    beta = r = 0.0
    out = []
    clock = time.perf_counter_ns
    for k in range(n):
        t0 = clock()
        d = 0.01 * math.sin(k * 0.001)
        bd = (kf + kr) / (m * v) * beta + ((a * kf - b * kr) / (m * v * v) - 1.0) * r - kf / (m * v) * d
        rd = (a * kf - b * kr) / iz * beta + (a * a * kf + b * b * kr) / (iz * v) * r - a * kf / iz * d
        beta += dt * bd
        r += dt * rd
        out.append(clock() - t0)
    return out


def plant_steps(n: int) -> list[int]:
    params = PlantParams()
    plant = Plant(params, get_scenario("slalom"))
    plant.reset(noise=True, seed=1)
    out = []
    clock = time.perf_counter_ns
    cmd = ActuatorCommands()
    for k in range(n):
        if k % 10 == 0:
            cmd = passthrough_commands(plant.sensors(), params)
        t0 = clock()
        plant.step(cmd)
        out.append(clock() - t0)
    return out


def pct(xs: list[int], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] / 1000.0


def main() -> None:
    gc.collect()
    n = 20_000
    plant_steps(2000)
    bicycle_reference(2000)
    steps = plant_steps(n)
    ref = bicycle_reference(n)
    p50, p99 = pct(steps, 0.5), pct(steps, 0.99)
    r50, r99 = pct(ref, 0.5), pct(ref, 0.99)
    print(f"Plant.step (1 ms physics): p50 {p50:.1f} µs  p99 {p99:.1f} µs  mean {statistics.mean(steps) / 1e3:.1f} µs")
    print(f"reference 2-DOF Euler step: p50 {r50:.2f} µs  p99 {r99:.2f} µs")
    print(f"ratio plant/reference (p50): {p50 / r50:.1f}x")
    t0 = time.perf_counter()
    res = simulate(get_scenario("slalom"), duration_s=10.0, noise=True, seed=1)
    wall = time.perf_counter() - t0
    sim_s = float(res.log.t_s[-1])
    print(f"10 s slalom (pass-through, 10 ms sampling, logging): {wall:.3f} s wall for {sim_s:.2f} s simulated")
    print(f"real-time factor: {sim_s / wall:.1f}x (target >= 20x)")


if __name__ == "__main__":
    main()
