"""Driver-intention interpretation: reference sideslip and yaw rate, eqs. (24)-(27), and the 'dyn' baseline.

Proposed (multi-mode, kinematic): conventional desired yaw rate omega_rd from (7) (computed in the
feedforward); under oblique compensation the desired sideslip is beta_d = delta_oc and the desired yaw rate
omega_r,max (25). Adhesion limits (26)-(27), ERRATA: applied on magnitudes with the sign kept,
    beta_ref    = eta_2 sgn(delta_oc) min(|delta_oc|, atan(0.02 mu g))
    omega_r,ref = sgn(omega_rd) min(|omega_rd|, |omega_r,max|)
Weighting beta_d by the oblique weight eta_2 (instead of the hard switch of (27)) keeps the reference
continuous when the oblique mode blends in or exits, and makes it 0 when oblique is not engaged; the yaw
branch uses (26), which equals (27) whenever delta_f > delta_f,max.

'dyn' (ref. [9], steady-state dynamics): omega_d = v delta_f / (L (1 + K v^2)) limited by
|omega_d| <= k mu g / v_x (k = ``dyn_yaw_limit_factor``, 1), beta_d = 0, no oblique mode.
Units: rad, rad/s, m/s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller_svc.core.config import FeedforwardParams, VehicleParams
from controller_svc.core.feedforward import FeedforwardOutput
from controller_svc.core.tyre_forces import GRAVITY_MPS2
from controller_svc.core.vehicle_model import stability_factor


class Reference(NamedTuple):
    beta_ref: float
    omega_r_ref: float


def _copysign_min(value: float, limit: float) -> float:
    return math.copysign(min(abs(value), abs(limit)), value)


def kinematic_reference(fp: FeedforwardParams, ff: FeedforwardOutput, mu: float) -> Reference:
    """Eqs. (24)-(27), proposed controller."""
    beta_lim = math.atan(fp.sideslip_limit_factor_s2pm * mu * GRAVITY_MPS2)
    beta_ref = ff.eta2 * _copysign_min(ff.delta_oc, beta_lim) if ff.delta_oc != 0.0 else 0.0
    return Reference(beta_ref, _copysign_min(ff.omega_rd, ff.omega_r_max))


def steady_state_reference(
    fp: FeedforwardParams, vp: VehicleParams, v_x: float, delta_f: float, mu: float
) -> Reference:
    """'dyn' baseline: bicycle-model steady-state yaw gain, limited by mu g / v_x; beta_d = 0."""
    k = stability_factor(vp)
    omega = v_x * delta_f / (vp.wheelbase_m * (1.0 + k * v_x * v_x))
    return Reference(0.0, _copysign_min(omega, fp.dyn_yaw_limit_factor * mu * GRAVITY_MPS2 / v_x))
