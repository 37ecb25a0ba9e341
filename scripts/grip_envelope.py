"""Grip envelope of the plant: peak lateral acceleration in a slow ramp steer (issue 15, item 5).

Constant speed (PI speed hold on the four motors), both front wheels steered by a slow ramp
(``--rate`` deg/s at the road wheel, default 1 °/s, i.e. quasi-static), until the car spins
(|β| > 15°), the steer reaches the end stop, or the lateral acceleration has fallen 5 % below its
peak. Reports the peak |a_y|/g (CG, noise-free, 50 ms moving average) and the steer and sideslip at
the peak, for each road μ and each tyre friction scale (TyreParams.friction_scale: tyre μ =
scale·road μ, CarSim's tyre-data μ against the road's; 1.0 = "physical", today's plant).

    .venv/bin/python scripts/grip_envelope.py
    .venv/bin/python scripts/grip_envelope.py --speed 60 --scales 1.0 1.25 1.35 --mu 0.85 0.35

The paper (CarSim) reaches 0.92-1.01 g on μ 0.85 and 0.47-0.50 g on μ 0.35.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.core.types import Manoeuvre
from plant_svc.core import ActuatorCommands, Plant, PlantParams, Scenario, TyreParams
from plant_svc.core.manoeuvres import open_course
from plant_svc.core.params import PAPER_FRICTION_SCALE

G = 9.81


def ramp_steer_peak(mu: float, speed_kmh: float, scale: float, rate_degps: float) -> dict:
    v_t = speed_kmh / 3.6
    params = PlantParams(tyre=TyreParams(friction_scale=scale))
    sc = Scenario(
        name="ramp_steer",
        manoeuvre=Manoeuvre.NONE,
        course=open_course(),
        entry_speed_mps=v_t,
        mu=mu,
        preview_s=0.5,
        duration_s=600.0,
    )
    plant = Plant(params, sc)
    plant.reset(noise=False)
    veh = plant.vehicle
    dt = params.dt_s
    m, r_w = params.vehicle.mass_kg, params.tyre.rolling_radius_m
    lim = params.steering.limit_front_rad
    integ = 0.5 * 1.225 * 0.62 * v_t * v_t + 0.01 * m * G
    kp = ki = 3.0 * m
    window = round(0.05 / dt)
    buf = np.zeros(window)
    best = {"a_y_g": 0.0, "steer_deg": 0.0, "beta_deg": 0.0, "v_kmh": speed_kmh, "end": "time"}
    k = 0
    while True:
        t = k * dt
        delta = min(math.radians(rate_degps) * t, lim)
        err = v_t - veh.v_x
        integ += ki * err * dt
        tq = (kp * err + integ) * r_w / 4.0
        plant.step(ActuatorCommands(steer_rad=(delta, delta, 0.0, 0.0), torque_nm=(tq,) * 4))
        buf[k % window] = abs(veh.a_y)
        k += 1
        if k < window:
            continue
        ay = float(buf.mean()) / G
        beta = math.degrees(math.atan2(veh.v_y, max(abs(veh.v_x), 1e-6)))
        if ay > best["a_y_g"]:
            best.update(a_y_g=ay, steer_deg=math.degrees(delta), beta_deg=beta, v_kmh=veh.v_x * 3.6)
        if abs(beta) > 15.0:
            best["end"] = "spin"
            break
        if ay < 0.95 * best["a_y_g"]:
            best["end"] = "past peak"
            break
        if delta >= lim and t > lim / math.radians(rate_degps) + 5.0:
            best["end"] = "end stop"
            break
        if t > 300.0:
            break
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speed", type=float, default=60.0, help="km/h (default 60)")
    ap.add_argument("--rate", type=float, default=1.0, help="road-wheel steer rate, deg/s (default 1)")
    ap.add_argument("--mu", type=float, nargs="+", default=[0.85, 0.35])
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, PAPER_FRICTION_SCALE])
    args = ap.parse_args()
    paper = {0.85: "0.92-1.01", 0.35: "0.47-0.50"}
    print(f"ramp steer at {args.speed:.0f} km/h, {args.rate:g} °/s road wheel, noise off")
    print(
        f"{'road mu':>7} {'scale':>6} {'peak a_y [g]':>12} {'/(mu g)':>8} {'steer [deg]':>11} {'beta [deg]':>10}"
        f" {'v [km/h]':>8}  {'end':<9} paper [g]"
    )
    for mu in args.mu:
        for scale in args.scales:
            r = ramp_steer_peak(mu, args.speed, scale, args.rate)
            print(
                f"{mu:7.2f} {scale:6.3f} {r['a_y_g']:12.3f} {r['a_y_g'] / mu:8.3f} {r['steer_deg']:11.2f}"
                f" {r['beta_deg']:10.2f} {r['v_kmh']:8.1f}  {r['end']:<9} {paper.get(mu, '-')}",
                flush=True,
            )


if __name__ == "__main__":
    main()
