"""Single-point preview driver with a speed holder (DESIGN.md §9), running at the physics rate.

States: steering-wheel angle δ_sw [rad] (first-order lag output), speed-error integral [m/s²].
Inputs: course position x, y [m], heading ψ [rad], speed v_x [m/s], time t [s].
Outputs: δ_sw [rad], δ̇_sw [rad/s], longitudinal acceleration request a_x,req [m/s²].

Steering law (path following):
    a_y,des = 2·[y_ref(x + vT) − y − vT·ψ]/T²
    δ_f,des = (L/v² + K_us)·a_y,des,   δ_sw,des = i_s·δ_f,des
    T_lag·δ̇_sw = δ_sw,des − δ_sw     (rate- and angle-limited like a human arm)
with v floored at ``min_speed_for_preview_mps`` so the gain stays finite at standstill; L, K_us and
the steering ratio i_s are the driver's belief (Table 2's bicycle), not the plant's truth. An
open-loop scenario (step steer, sine with dwell) replaces δ_sw,des by its profile.
Speed law: a_x,req = K_p·(v_ref − v_x) + K_i·∫(v_ref − v_x)dt, limited to ±10 m/s² with the
integral clamped to the same band (anti-windup).
"""

from __future__ import annotations

import math

from plant_svc.core.manoeuvres import Scenario
from plant_svc.core.params import DriverParams


class PreviewDriver:
    __slots__ = (
        "_alpha",
        "_dt",
        "_p",
        "_scenario",
        "_v_ref",
        "accel_req_mps2",
        "integral_mps2",
        "steer_wheel_rad",
        "steer_wheel_rate_radps",
    )

    def __init__(self, params: DriverParams, dt_s: float) -> None:
        self._p = params
        self._dt = dt_s
        self._alpha = 1.0 - math.exp(-dt_s / params.steer_lag_s)
        self._scenario: Scenario | None = None
        self._v_ref = 0.0
        self.steer_wheel_rad = 0.0
        self.steer_wheel_rate_radps = 0.0
        self.accel_req_mps2 = 0.0
        self.integral_mps2 = 0.0

    def reset(self, scenario: Scenario, v_ref_mps: float, accel_feedforward_mps2: float = 0.0) -> None:
        """Start straight, holding ``v_ref_mps``; the integral starts at the road-load feedforward."""
        self._scenario = scenario
        self._v_ref = v_ref_mps
        self.steer_wheel_rad = 0.0
        self.steer_wheel_rate_radps = 0.0
        lim = self._p.accel_limit_mps2
        self.integral_mps2 = min(max(accel_feedforward_mps2, -lim), lim)
        self.accel_req_mps2 = self.integral_mps2

    def step(self, t_s: float, x_m: float, y_m: float, psi_rad: float, v_x_mps: float) -> None:
        p = self._p
        sc = self._scenario
        if sc is None:
            raise RuntimeError("PreviewDriver.step before reset")
        if sc.open_loop_steer is not None:
            target = sc.open_loop_steer.angle_rad(t_s)
        else:
            v = max(v_x_mps, p.min_speed_for_preview_mps)
            t_prev = sc.preview_s
            d = v * t_prev
            ay_des = 2.0 * (sc.course.y_ref(x_m + d) - y_m - d * psi_rad) / (t_prev * t_prev)
            target = p.ratio_at(v_x_mps) * (p.wheelbase_m / (v * v) + p.understeer_gradient_radpmps2) * ay_des
        lim = p.max_steering_wheel_angle_rad
        target = min(max(target, -lim), lim)
        old = self.steer_wheel_rad
        delta = self._alpha * (target - old)
        max_step = p.max_steering_wheel_rate_radps * self._dt
        delta = min(max(delta, -max_step), max_step)
        self.steer_wheel_rad = old + delta
        self.steer_wheel_rate_radps = delta / self._dt
        err = self._v_ref - v_x_mps
        a_lim = p.accel_limit_mps2
        integral = self.integral_mps2 + p.speed_ki_per_s2 * err * self._dt
        integral = min(max(integral, -a_lim), a_lim)
        self.integral_mps2 = integral
        self.accel_req_mps2 = min(max(p.speed_kp_per_s * err + integral, -a_lim), a_lim)
