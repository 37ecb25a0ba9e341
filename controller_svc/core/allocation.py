"""Longitudinal force (54) and the torque-allocation QP (55)-(59) on OSQP.

Decision variable u = [F_x,FL, F_x,FR, F_x,RL, F_x,RR] in kN (scaled so the QP is well conditioned).
Targets v = [F_x, Delta M_4WD] (kN, kN*m) with F_x = m a_x,req (54). ERRATA reading of (55): squared,
weighted least squares

    min (v - B_d u)^T W_1 (v - B_d u) + u^T diag(W_s(|s_ij|)) u
    s.t. max(-T_max/R, -mu F_z) <= F_x,ij <= min(T_max/R, mu F_z)          (the two boxes intersected)

    B_d = [[1, 1, 1, 1], [B_d1..B_d4]]                                                            (56)
    B_d1 = a sin d_f - l/2 cos d_f, B_d2 = a sin d_f + l/2 cos d_f,
    B_d3 = -b sin d_r - l/2 cos d_r, B_d4 = -b sin d_r + l/2 cos d_r      (57, ERRATA: cos, not sin)

W_s of (58) uses |s| (ERRATA) so it stays positive and the QP convex (P = 2(B^T W_1 B + W_s) > 0). Its
step at |s| = 0.2 (0.0016 -> 0.0010) is smoothed by a tanh blend of the two pieces over
``ws_blend_width``; it is floored at ``ws_min``. Deviation: the paper's W_1 = 0.001 against W_s ~ 0.0008
would leave a ~17 % F_x tracking bias with squared norms, so W_1 defaults to 1 (tracking dominates,
bias < 0.1 %); W_s keeps the paper's numbers.

T_max(omega) is the motor envelope: peak torque up to the base speed P/T_peak, then P/|omega|.
OSQP: fixed sparsity (P upper triangle 4x4 stored explicitly, A = I), ``update(q, l, u, Px)`` values only,
warm start, polishing off, ``solve(raise_error=False)`` and ``info.status_val`` checked every cycle.
Fallback when the status is not solved or the result is not finite: the closed-form unconstrained
minimiser (B^T W_1 B + W_s)^-1 B^T W_1 v, clipped to the boxes. Torques T = F_x R (59).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from controller_svc.core.config import AllocationParams, MotorParams, VehicleParams
from controller_svc.core.qp import FastOsqp

Quad = tuple[float, float, float, float]

_ROWS, _COLS = np.triu_indices(4)
_ORDER = np.lexsort((_ROWS, _COLS))  # CSC order: by column, then row
_P_ROWS = _ROWS[_ORDER]
_P_COLS = _COLS[_ORDER]
_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_P_PAIRS = tuple(zip(_P_ROWS.tolist(), _P_COLS.tolist(), strict=True))


class AllocationResult(NamedTuple):
    torque_nm: Quad
    force_n: Quad
    lower_n: Quad
    upper_n: Quad
    status: int
    iterations: int
    fallback: bool
    mz_achieved_nm: float
    fx_achieved_n: float


def motor_torque_limit(mp: MotorParams, wheel_speed_radps: float) -> float:
    """Motor envelope: constant torque to the base speed, then constant power (N*m)."""
    w = abs(wheel_speed_radps)
    if w <= mp.base_speed_radps:
        return mp.peak_torque_nm
    return mp.peak_power_w / w


def slip_weight(ap: AllocationParams, slip: float) -> float:
    """W_s of eq. (58) on |s| with the step at the first break smoothed (per kN^2)."""
    s = abs(slip)
    if s > ap.ws_break_high:
        w = ap.ws_high_slope * s + ap.ws_high_offset
    else:
        low = ap.ws_low_slope * s + ap.ws_low_offset
        mid = ap.ws_mid_slope * s + ap.ws_mid_offset
        blend = 0.5 * (1.0 - math.tanh((s - ap.ws_break_low) / ap.ws_blend_width))
        w = blend * low + (1.0 - blend) * mid
    return max(w, ap.ws_min)


def yaw_lever_arms(vp: VehicleParams, steer_rad: Quad) -> Quad:
    """Row 2 of B_d, eq. (57) with ERRATA's cos terms (m)."""
    a, b, hl = vp.cog_to_front_axle_m, vp.cog_to_rear_axle_m, 0.5 * vp.track_width_m
    fl, fr, rl, rr = steer_rad
    return (
        a * math.sin(fl) - hl * math.cos(fl),
        a * math.sin(fr) + hl * math.cos(fr),
        -b * math.sin(rl) - hl * math.cos(rl),
        -b * math.sin(rr) + hl * math.cos(rr),
    )


def force_bound(
    vp: VehicleParams, mp: MotorParams, torque_limit_nm: float, wheel_speed: Quad, fz: Quad, mu: float
) -> list[float]:
    """Per wheel, the bound of the intersection of the motor box and the adhesion box, ±bound (N)."""
    r = vp.tyre_radius_m
    return [min(min(motor_torque_limit(mp, wheel_speed[i]), torque_limit_nm) / r, mu * max(fz[i], 0.0))
            for i in range(4)]


def equal_split_torques(vp: VehicleParams, mp: MotorParams, torque_limit_nm: float, a_x_req: float,
                        wheel_speed: Quad) -> Quad:
    """Equal torque per wheel from F_x = m a_x,req (passive strategy and degraded mode), N*m."""
    t = vp.mass_kg * a_x_req * vp.tyre_radius_m / 4.0
    out = []
    for w in wheel_speed:
        lim = min(motor_torque_limit(mp, w if math.isfinite(w) else 0.0), torque_limit_nm)
        out.append(min(max(t, -lim), lim))
    return (out[0], out[1], out[2], out[3])


class TorqueAllocator:
    """The QP of eqs. (55)-(59), set up once with a fixed sparsity pattern."""

    def __init__(self, ap: AllocationParams) -> None:
        self.params = ap
        self._solver = osqp.OSQP()
        indptr = np.array([0, 1, 3, 6, 10])
        # Every upper-triangle entry is stored explicitly, so later Px updates never change the pattern.
        self._p_pattern = sp.csc_matrix((np.ones(10), _P_ROWS.copy(), indptr), shape=(4, 4))
        a_mat = sp.csc_matrix((np.ones(4), np.arange(4), np.arange(5)), shape=(4, 4))
        self._solver.setup(
            self._p_pattern, np.zeros(4), a_mat, -np.ones(4), np.ones(4),
            verbose=False, polishing=False, warm_starting=True,
            eps_abs=ap.osqp_eps, eps_rel=ap.osqp_eps, max_iter=ap.osqp_max_iter,
        )
        self._qp = FastOsqp(self._solver)
        self._b = np.empty((2, 4))
        self._b[0, :] = 1.0
        self._w1 = np.array([ap.w1_force_per_kn2, ap.w1_moment_per_knm2])

    def solve(
        self, vp: VehicleParams, mp: MotorParams, torque_limit_nm: float, fx_req_n: float, mz_req_nm: float,
        steer_rad: Quad, fz: Quad, slip: Quad, wheel_speed: Quad, mu: float,
    ) -> AllocationResult:
        ap = self.params
        b = self._b
        # The matrix products stay numpy's: BLAS rounds differently from Python arithmetic (fused
        # multiply-adds), and the runs are reproducible bit for bit. Elementwise steps on floats round
        # exactly as numpy's do, and are cheaper on four values.
        b[1, :] = yaw_lever_arms(vp, steer_rad)
        bw = b.T * self._w1
        h = bw @ b
        g = bw @ np.array([fx_req_n * 1e-3, mz_req_nm * 1e-3])
        hl = h.tolist()
        for k, s in enumerate(slip):
            hl[k][k] += slip_weight(ap, s)
        hi_n = force_bound(vp, mp, torque_limit_nm, wheel_speed, fz, mu)
        lo_n = [-u for u in hi_n]
        lo = np.array([v * 1e-3 for v in lo_n])
        hi = np.array([v * 1e-3 for v in hi_n])
        qp = self._qp
        qp.update(q=-2.0 * g, l=lo, u=hi, Px=np.array([2.0 * hl[i][j] for i, j in _P_PAIRS]))
        status, iters, x = qp.solve()
        fallback = status != _SOLVED or x is None or not np.isfinite(x).all()
        if fallback:
            x = self.closed_form(np.array(hl), g)
        f = np.minimum(np.maximum(x, lo), hi) * 1e3
        mz = float(b[1] @ f)
        fl = f.tolist()
        r = vp.tyre_radius_m
        t0, t1, t2, t3 = (v * r for v in fl)
        return AllocationResult(
            (t0, t1, t2, t3), tuple(fl), tuple(lo_n), tuple(hi_n), status, iters, bool(fallback), mz,
            float(f.sum()),
        )

    @staticmethod
    def closed_form(h: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Unconstrained minimiser of the QP objective (H positive definite)."""
        try:
            x = np.linalg.solve(h, g)
        except np.linalg.LinAlgError:
            x = np.zeros(4)
        if not np.all(np.isfinite(x)):
            x = np.zeros(4)
        return x
