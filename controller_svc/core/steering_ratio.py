"""Variable steering ratio, eqs. (8)-(11): delta_f = delta_sw / i_w(v_x).

Input v_x (m/s); output i_w (dimensionless). Zones of eq. (9):
  * v_x < v1:        i_w = max(i_wr, 8.5), with the yaw-gain ratio of eq. (10) read as ERRATA does
                     (the wheelbase restored): i_wr = (v_x / (L G_wr)) / (1 + K v_x^2), K the stability
                     factor;
  * v1 <= v_x <= v2: ERRATA's reading of eq. (11): chi is the transition-zone ratio itself, a logistic
                     blend in speed from i_min to i_max centred at (v1+v2)/2 with width 1.3 m/s. We
                     normalise the logistic so that it equals i_min at v1 and i_max at v2 exactly; i_w is
                     then continuous at v2 (90 km/h) by construction;
  * v_x > v2:        i_w = i_fixed (21.5).
Known paper issue kept visible: at v1 (40 km/h) the low zone gives i_wr ~ 15.2 with Table 2, the
transition zone starts at i_min = 18.55, so i_w steps there (see CONTROL.md).
The result is clamped to [ratio_low_speed_min, max(i_max, i_fixed)].
"""

from __future__ import annotations

import math

from controller_svc.core.config import SteeringRatioParams, VehicleParams
from controller_svc.core.vehicle_model import stability_factor


def yaw_gain_ratio(vp: VehicleParams, sp: SteeringRatioParams, v_x: float) -> float:
    """i_wr of eq. (10), ERRATA reading."""
    k = stability_factor(vp)
    return (v_x / (vp.wheelbase_m * sp.yaw_gain_target_1ps)) / (1.0 + k * v_x * v_x)


def _logistic(x: float) -> float:
    if x >= 0.0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


def steering_ratio(vp: VehicleParams, sp: SteeringRatioParams, v_x: float) -> float:
    """i_w(v_x) of eq. (9); symmetric in the sign of v_x."""
    v = abs(v_x)
    v1, v2 = sp.transition_start_speed_mps, sp.transition_end_speed_mps
    top = max(sp.ratio_transition_max, sp.ratio_fixed)
    if v < v1:
        i_w = max(yaw_gain_ratio(vp, sp, v), sp.ratio_low_speed_min)
    elif v <= v2:
        mid = 0.5 * (v1 + v2)
        w = sp.transition_width_mps
        lo = _logistic((v1 - mid) / w)
        hi = _logistic((v2 - mid) / w)
        chi = (_logistic((v - mid) / w) - lo) / (hi - lo)
        i_w = sp.ratio_transition_min + (sp.ratio_transition_max - sp.ratio_transition_min) * chi
    else:
        i_w = sp.ratio_fixed
    return min(max(i_w, sp.ratio_low_speed_min), top)
