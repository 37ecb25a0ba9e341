"""Sensor sample: what the plant puts on the bus every control period, in SI units.

Noise: zero-mean Gaussian, σ from SensorParams (Table 3 variances → σ = √variance), drawn at sampling
time from the plant's seeded numpy Generator in a fixed order, so a run is reproducible; a
noise-free run draws nothing. Every value is then clamped to its CAN contract range
(dbc/vehicle.dbc) and the names of clamped signals are reported in ``saturated_signals``.
μ̂ = true μ + configurable bias, clipped to [0, 1.2].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.core.types import SteerModeRequest

_DEG = math.pi / 180.0

# CAN contract ranges (dbc/vehicle.dbc), converted to SI.
RANGE_V_X_MPS = (-20.0, 80.0)
RANGE_ACCEL_MPS2 = (-20.0, 20.0)
RANGE_YAW_RATE_RADPS = (-160.0 * _DEG, 160.0 * _DEG)
RANGE_BETA_RAD = (-80.0 * _DEG, 80.0 * _DEG)
RANGE_STEER_WHEEL_RAD = (-900.0 * _DEG, 900.0 * _DEG)
RANGE_STEER_WHEEL_RATE_RADPS = (-2000.0 * _DEG, 2000.0 * _DEG)
RANGE_ACCEL_REQ_MPS2 = (-10.0, 10.0)
RANGE_WHEEL_SPEED_RADPS = (-240.0, 240.0)
RANGE_MU_EST = (0.0, 1.2)
RANGE_STEER_FRONT_RAD = (-30.0 * _DEG, 30.0 * _DEG)
RANGE_STEER_REAR_RAD = (-6.0 * _DEG, 6.0 * _DEG)
RANGE_TORQUE_NM = (-1000.0, 1000.0)


@dataclass(frozen=True, kw_only=True)
class SensorSample:
    """One control-period sample (SI units). Wheel arrays in hil.core.types.Wheel order."""

    t_ns: int
    v_x_mps: float
    a_x_mps2: float
    a_y_mps2: float
    yaw_rate_radps: float
    beta_rad: float
    delta_sw_rad: float
    delta_sw_rate_radps: float
    a_x_req_mps2: float
    steer_mode_req: SteerModeRequest
    wheel_speed_radps: tuple[float, float, float, float]
    mu_est: float
    steer_actual_rad: tuple[float, float, float, float]
    torque_actual_nm: tuple[float, float, float, float]
    saturated_signals: frozenset[str] = frozenset()

    @property
    def saturated(self) -> bool:
        return bool(self.saturated_signals)


def clamp(value: float, bounds: tuple[float, float], name: str, saturated: set[str]) -> float:
    lo, hi = bounds
    if value < lo:
        saturated.add(name)
        return lo
    if value > hi:
        saturated.add(name)
        return hi
    return value
