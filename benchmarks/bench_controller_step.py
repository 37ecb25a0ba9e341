"""Controller step time per strategy, p50/p99, against references measured in the same run.

References: a bare OSQP solve of the same 4-variable allocation problem (update + solve), and a
no-op step (the controller's supervision + sanitiser with the passive strategy). Targets: proposed
p99 <= 0.3 ms, mpc p99 <= 1.5 ms. Run: .venv/bin/python benchmarks/bench_controller_step.py [cycles]
"""

from __future__ import annotations

import gc
import math
import sys
import time

import numpy as np

from controller_svc.core import Controller, ControllerInputs
from controller_svc.core.allocation import TorqueAllocator
from controller_svc.core.config import AllocationParams, MotorParams, VehicleParams
from hil.core.types import SteerModeRequest


def _inputs(k: int, rng: np.random.Generator) -> ControllerInputs:
    t = k * 0.01
    sw = math.radians(60) * math.sin(2 * math.pi * 0.5 * t)
    return ControllerInputs(
        v_x_mps=25.0, a_x_mps2=0.2, a_y_mps2=3.0 * math.sin(2 * math.pi * 0.5 * t) + rng.normal(0, 0.2),
        yaw_rate_radps=0.15 * math.sin(2 * math.pi * 0.5 * t - 0.3) + rng.normal(0, 0.0106),
        beta_rad=0.01 * math.sin(2 * math.pi * 0.5 * t) + rng.normal(0, 0.0033), delta_sw_rad=sw,
        delta_sw_rate_radps=math.radians(60) * math.pi * math.cos(math.pi * t), a_x_req_mps2=0.3,
        steer_mode_req=SteerModeRequest.AUTO, wheel_speed_radps=(75.7, 75.9, 75.6, 75.8), mu_est=0.85,
        steer_actual_rad=(sw / 21.5, sw / 21.5, 0.0, 0.0), torque_actual_nm=(50.0, 50.0, 50.0, 50.0),
    )


def _measure(fn, n: int) -> np.ndarray:
    out = np.empty(n)
    for k in range(n):
        t0 = time.perf_counter_ns()
        fn(k)
        out[k] = time.perf_counter_ns() - t0
    return out[n // 10 :] * 1e-3  # us, warm-up dropped


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    rng = np.random.default_rng(0)
    inputs = [_inputs(k, rng) for k in range(n)]
    vp, mp = VehicleParams(), MotorParams()
    alloc = TorqueAllocator(AllocationParams())
    fz = (4500.0, 4500.0, 4300.0, 4300.0)

    def bare_qp(k: int) -> None:
        alloc.solve(vp, mp, 1000.0, 550.0, 300.0 * math.sin(k * 0.03), (0.03, 0.03, 0.0, 0.0), fz,
                    (0.01, 0.01, 0.01, 0.01), (75.7,) * 4, 0.85)

    results = {}
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        results["ref: bare allocation QP"] = _measure(bare_qp, n)
        for name in ("passive", "proposed", "dyn", "mpc"):
            c = Controller(strategy=name)
            results[f"step: {name}"] = _measure(lambda k, c=c: c.step(inputs[k], k * 10_000_000), n)
    finally:
        gc.enable()
    ref_noop = np.percentile(results["step: passive"], 50)
    ref_qp = np.percentile(results["ref: bare allocation QP"], 50)
    print(f"{'case':28s} {'p50 us':>9s} {'p99 us':>9s} {'max us':>9s} {'p50/noop':>9s} {'p50/QP':>8s}")
    for name, t in results.items():
        p50, p99 = np.percentile(t, 50), np.percentile(t, 99)
        print(f"{name:28s} {p50:9.1f} {p99:9.1f} {t.max():9.1f} {p50 / ref_noop:9.2f} {p50 / ref_qp:8.2f}")
    print("targets: proposed p99 <= 300 us, mpc p99 <= 1500 us (VM stalls make max meaningless)")


if __name__ == "__main__":
    main()
