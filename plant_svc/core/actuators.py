"""Actuator dynamics: four steer-by-wire corners, eq. (60), and four in-wheel motors, eq. (61).

Each channel is the second-order system ẍ = ω_n²(u − x) − 2ζω_n ẋ with states x (output) and ẋ,
discretised exactly for a zero-order-hold input (matrix exponential, computed once), so the
step response at dt = 1 ms equals the continuous one sampled. Units: rad and rad/s for steering,
N·m and N·m/s for torque.

Steering, eq. (60): G(s) = 2209/(s² + 77.08 s + 2209) (ω_n = 47 rad/s, ζ = 0.82). The command is
clipped to the end stop (±30° front, ±6° rear); the output obeys a rate limit and an inelastic end
stop, so the second-order overshoot never carries the wheel past the stop.

Motors, eq. (61): G(s) = 1/(1.25e-5 s² + 0.005 s + 1) (ω_n ≈ 283 rad/s, ζ ≈ 0.71). Command and
output are limited to the torque–speed envelope min(T_peak, P/|ω|) at the present wheel speed
(drive and regeneration alike), with the motoring torque faded to zero near the maximum speed and
the braking torque faded to zero at standstill, so braking never turns a wheel backwards; the
direction of travel (forward, or reverse when requested) decides which side is braking
(MotorParams.torque_bounds_nm).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.linalg import expm

from plant_svc.core.params import MotorParams, SteeringActuatorParams


@functools.lru_cache(maxsize=64)
def zoh_second_order(omega_n: float, zeta: float, dt_s: float) -> tuple[float, float, float, float, float, float]:
    """Exact ZOH discretisation of ẍ = ω_n²(u − x) − 2ζω_n ẋ: (Φ11, Φ12, Φ21, Φ22, Γ1, Γ2).

    Cached: scipy's expm takes milliseconds even for this 3×3, and every plant built for a run needs it."""
    a = np.array([[0.0, 1.0, 0.0], [-(omega_n**2), -2.0 * zeta * omega_n, omega_n**2], [0.0, 0.0, 0.0]])
    m = expm(a * dt_s)
    return (
        float(m[0, 0]),
        float(m[0, 1]),
        float(m[1, 0]),
        float(m[1, 1]),
        float(m[0, 2]),
        float(m[1, 2]),
    )


class SteeringActuators:
    """Four steer-by-wire corners in hil.core.types.Wheel order. ``angle_rad[i]`` is the output."""

    __slots__ = ("_limits", "_p", "_rate", "_rate_step", "angle_rad", "rate_radps")

    def __init__(self, params: SteeringActuatorParams, dt_s: float) -> None:
        self._p = zoh_second_order(params.natural_frequency_radps, params.damping_ratio, dt_s)
        lf, lr = params.limit_front_rad, params.limit_rear_rad
        self._limits = (lf, lf, lr, lr)
        self._rate = params.rate_limit_radps
        self._rate_step = params.rate_limit_radps * dt_s
        self.angle_rad = [0.0, 0.0, 0.0, 0.0]
        self.rate_radps = [0.0, 0.0, 0.0, 0.0]

    def reset(self) -> None:
        self.angle_rad = [0.0, 0.0, 0.0, 0.0]
        self.rate_radps = [0.0, 0.0, 0.0, 0.0]

    def step(self, command_rad) -> None:
        p11, p12, p21, p22, g1, g2 = self._p
        rate, rate_step = self._rate, self._rate_step
        ang, vel = self.angle_rad, self.rate_radps
        for i in range(4):
            lim = self._limits[i]
            u = command_rad[i]
            if u > lim:
                u = lim
            elif u < -lim:
                u = -lim
            x0, v0 = ang[i], vel[i]
            x1 = p11 * x0 + p12 * v0 + g1 * u
            v1 = p21 * x0 + p22 * v0 + g2 * u
            dx = x1 - x0
            if dx > rate_step:
                x1, v1 = x0 + rate_step, rate
            elif dx < -rate_step:
                x1, v1 = x0 - rate_step, -rate
            elif v1 > rate:
                v1 = rate
            elif v1 < -rate:
                v1 = -rate
            if x1 >= lim:
                x1 = lim
                v1 = min(v1, 0.0)
            elif x1 <= -lim:
                x1 = -lim
                v1 = max(v1, 0.0)
            ang[i] = x1
            vel[i] = v1


class InWheelMotors:
    """Four in-wheel motors in hil.core.types.Wheel order. ``torque_nm[i]`` is the output."""

    __slots__ = ("_envelope", "_p", "torque_nm", "torque_rate_nmps")

    def __init__(self, params: MotorParams, dt_s: float) -> None:
        omega_n = 1.0 / math.sqrt(params.second_order_a2_s2)
        zeta = params.second_order_a1_s * omega_n / 2.0
        self._p = zoh_second_order(omega_n, zeta, dt_s)
        self._envelope = (params.peak_torque_nm, params.peak_power_w, params.speed_fade_start_radps,
                          params.max_speed_radps, params.max_speed_radps - params.speed_fade_start_radps,
                          1.0 / params.standstill_fade_speed_radps)
        self.torque_nm = [0.0, 0.0, 0.0, 0.0]
        self.torque_rate_nmps = [0.0, 0.0, 0.0, 0.0]

    def reset(self) -> None:
        self.torque_nm = [0.0, 0.0, 0.0, 0.0]
        self.torque_rate_nmps = [0.0, 0.0, 0.0, 0.0]

    def step(self, command_nm, wheel_speed_radps, reverse: bool = False) -> None:
        p11, p12, p21, p22, g1, g2 = self._p
        peak, power, fade_start, max_speed, fade_span, inv_stand = self._envelope
        out, vel = self.torque_nm, self.torque_rate_nmps
        for i in range(4):
            # MotorParams.torque_bounds_nm, inlined (4 calls per 1 ms step), same operations.
            ws = wheel_speed_radps[i]
            w = abs(ws)
            env = peak if w * peak <= power else power / w
            if reverse:
                ws = -ws
            if ws >= 0.0:
                fade = 1.0
                if ws > fade_start:
                    fade = max(0.0, (max_speed - ws) / fade_span)
                brake = ws * inv_stand
                lo, hi = -env * (brake if brake < 1.0 else 1.0), env * fade
            else:
                lo, hi = 0.0, env
            if reverse:
                lo, hi = -hi, -lo
            u = command_nm[i]
            if u > hi:
                u = hi
            elif u < lo:
                u = lo
            x0, v0 = out[i], vel[i]
            x1 = p11 * x0 + p12 * v0 + g1 * u
            v1 = p21 * x0 + p22 * v0 + g2 * u
            if x1 >= hi:
                x1 = hi
                v1 = min(v1, 0.0)
            elif x1 <= lo:
                x1 = lo
                v1 = max(v1, 0.0)
            out[i] = x1
            vel[i] = v1
