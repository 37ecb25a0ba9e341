"""Coordination of FWS, RWS and 4WD from the tyre slip state, eqs. (41) and (49)-(53).

Inputs: per-wheel lateral-force estimates F_y,ij (N, eq. 45), vertical loads F_z,ij (N), slip ratios s_ij,
mu, the yaw-rate error omega_re (rad/s) and the steering-wheel angle delta_sw (rad).
    eta_ij  = (tanh((|F_y| - F_y(alpha_1)) / (F_y(alpha_2) - F_y(alpha_1))) + 1) / 2        (49)
    eta_4WD = min(min_ij eta_ij, mu), clamped to [0, 1]                                      (50)-(51)
    eta_FWS = (1 - eta_4WD) (tanh(omega_re delta_sw / 2) + 1) / 2                            (52)
    eta_RWS = 1 - eta_4WD - eta_FWS                                                          (53)
F_y(alpha_i) is eq. (48) at the zone boundary with the wheel's own F_z, slip and mu. The lateral-force
magnitude is used, so the weights are symmetric in the turn direction. A wheel whose boundary forces
coincide (no load) reports eta_ij = 1 and so never lowers the minimum.

Split of the requested yaw moment (41), with k < 0:
    delta_FWS = -eta_FWS Delta M_z / (a k_f)   (positive for a positive moment)
    delta_RWS = +eta_RWS Delta M_z / (b k_r)   (negative for a positive moment)
    Delta M_4WD = eta_4WD Delta M_z
"""

from __future__ import annotations

import math
from typing import NamedTuple

from controller_svc.core.config import TyreModelParams, VehicleParams
from controller_svc.core.tyre_zones import TyreZones, lateral_force_from, peak_load_n


class Weights(NamedTuple):
    eta_4wd: float
    eta_fws: float
    eta_rws: float


class YawMomentSplit(NamedTuple):
    delta_fws_rad: float
    delta_rws_rad: float
    delta_mz_4wd_nm: float


def wheel_weight(f_y: float, f1: float, f2: float) -> float:
    """Eq. (49) for one wheel."""
    span = f2 - f1
    if span < 1.0:
        return 1.0
    return 0.5 * (math.tanh((abs(f_y) - f1) / span) + 1.0)


def coordination_weights(
    tp: TyreModelParams,
    zones: TyreZones,
    f_y: tuple[float, float, float, float],
    f_z: tuple[float, float, float, float],
    slip: tuple[float, float, float, float],
    mu: float,
    omega_re: float,
    delta_sw: float,
) -> Weights:
    """Eqs. (49)-(53)."""
    # The zone boundaries are the same slip angles at every wheel; only the slip and the load differ.
    t1, shape1, t2, shape2 = zones.boundary_terms(tp, mu)
    eta1 = 1.0
    for fy_i, fz_i, s_i in zip(f_y, f_z, slip, strict=True):
        peak = peak_load_n(tp, fz_i)
        f1 = abs(lateral_force_from(t1, shape1, s_i, peak, mu))
        f2 = abs(lateral_force_from(t2, shape2, s_i, peak, mu))
        eta1 = min(eta1, wheel_weight(fy_i, f1, f2))
    eta_4wd = min(max(min(eta1, mu), 0.0), 1.0)
    eta_fws = (1.0 - eta_4wd) * 0.5 * (math.tanh(omega_re * delta_sw / 2.0) + 1.0)
    eta_rws = max(1.0 - eta_4wd - eta_fws, 0.0)
    return Weights(eta_4wd, eta_fws, eta_rws)


def split_yaw_moment(vp: VehicleParams, w: Weights, delta_mz_nm: float) -> YawMomentSplit:
    """Eq. (41) applied with the weights: each actuator produces its share of Delta M_z."""
    a, b = vp.cog_to_front_axle_m, vp.cog_to_rear_axle_m
    kf, kr = vp.cornering_stiffness_front_npr, vp.cornering_stiffness_rear_npr
    return YawMomentSplit(
        -w.eta_fws * delta_mz_nm / (a * kf),
        w.eta_rws * delta_mz_nm / (b * kr),
        w.eta_4wd * delta_mz_nm,
    )
