"""DYC model-predictive baseline ('mpc', ref. [38]): Delta M_z from a condensed QP on OSQP.

State x = [beta, omega_r] (rad, rad/s); input Delta M_z (held in kN*m inside the QP); the driver's front
angle delta_f = delta_sw/i_w is a known disturbance held over the horizon and the rear wheels stay at 0.
Model: Euler discretisation of (1)-(2), x(k+1) = (I + A0 T_s) x + T_s B0 [delta_f, 0]^T + [0, T_s/I_z] M.
Cost (Table 4): sum_{k=1..Np} (x_k - r)^T diag(q_beta, q_omega) (x_k - r) + sum_{j<Nc} R M_j^2
  + rho (sigma_beta^2 + sigma_omega^2), with r = [0, omega_ref] from the steady-state reference of the
  'dyn' interpretation, M_j held at M_{Nc-1} beyond Nc.
Constraints: |M_j| <= 5600 N*m (hard); |beta_k| <= atan(0.02 mu g) + sigma_beta and
|omega_k| <= 0.85 mu g / v + sigma_omega (soft, sigma >= 0: hard state bounds went infeasible).
Condensed (decision variables M_0..M_{Nc-1}, sigma_beta, sigma_omega); P and A are built once with a
fixed pattern (every entry that can be non-zero stored explicitly) and updated with Px, Ax, q, l, u;
warm start on, polishing off, adaptive_rho_interval = 25 (the automatic interval caused periodic
millisecond refactorisations: p99 4.6 ms -> 0.5 ms), status checked every cycle (failure -> Delta M_z = 0, flagged).
Q and R are the Table 4 values, taken as published: the PSO tuning of ref. [38] is not reproduced.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from controller_svc.core.config import FeedforwardParams, MpcParams, VehicleParams
from controller_svc.core.qp import FastOsqp
from controller_svc.core.tyre_forces import GRAVITY_MPS2
from controller_svc.core.vehicle_model import input_matrix, system_matrix

_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_INF = np.inf


class MpcOutput(NamedTuple):
    delta_mz_nm: float
    status: int
    iterations: int
    failed: bool


def _csc_with_order(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray]:
    """CSC matrix with the given explicit pattern, and the permutation from entry list to CSC data order."""
    tag = np.arange(1, rows.size + 1, dtype=float)
    mat = sp.csc_matrix((tag, (rows, cols)), shape=shape)
    order = (mat.data - 1).astype(np.int64)
    mat.data = np.ones_like(mat.data)
    return mat, order


class DycMpc:
    """Condensed MPC with soft state constraints; sized by ``MpcParams`` at construction."""

    def __init__(self, mp: MpcParams) -> None:
        self.params = mp
        np_, nc = mp.prediction_horizon, mp.control_horizon
        self._np, self._nc = np_, nc
        nz = nc + 2
        # Gamma entries: state row (k, comp) depends on input j iff j <= k-1 (k = 1..Np).
        g_k, g_j = [], []
        for k in range(1, np_ + 1):
            for j in range(min(k, nc)):
                g_k.append(k)
                g_j.append(j)
        self._g_k = np.array(g_k)
        self._g_j = np.array(g_j)
        # Power index for j < Nc-1 entries; the last column accumulates powers 0..k-Nc.
        self._g_t = self._g_k - 1 - self._g_j
        self._g_last = self._g_j == nc - 1
        # Constraint rows: for each k and comp: (x + sigma >= -lim), (x - sigma <= lim).
        rows, cols = [], []
        self._a_src = []  # (gamma entry index, comp, sign-of-slack or 0)
        n_state_rows = 4 * np_
        for e, (k, j) in enumerate(zip(g_k, g_j, strict=True)):
            for comp in (0, 1):
                base = 4 * (k - 1) + 2 * comp
                for r in (base, base + 1):
                    rows.append(r)
                    cols.append(j)
                    self._a_src.append(e * 2 + comp)
        slack_rows, slack_cols, slack_vals = [], [], []
        for k in range(1, np_ + 1):
            for comp in (0, 1):
                base = 4 * (k - 1) + 2 * comp
                slack_rows += [base, base + 1]
                slack_cols += [nc + comp, nc + comp]
                slack_vals += [1.0, -1.0]
        box_rows = list(range(n_state_rows, n_state_rows + nz))
        box_cols = list(range(nz))
        self._n_gamma_a = len(rows)
        all_rows = np.array(rows + slack_rows + box_rows)
        all_cols = np.array(cols + slack_cols + box_cols)
        self._m = n_state_rows + nz
        a_mat, self._a_order = _csc_with_order(all_rows, all_cols, (self._m, nz))
        self._a_src = np.array(self._a_src)
        self._a_fixed = np.array(slack_vals + [1.0] * nz)
        self._a_vals = np.empty(all_rows.size)
        self._a_vals[self._n_gamma_a:] = self._a_fixed
        pu_r, pu_c = np.triu_indices(nc)
        p_rows = np.concatenate([pu_r, [nc, nc + 1]])
        p_cols = np.concatenate([pu_c, [nc, nc + 1]])
        _, self._p_order = _csc_with_order(p_rows, p_cols, (nz, nz))
        self._pu = (pu_r, pu_c)
        self._solver = osqp.OSQP()
        l0 = np.full(self._m, -1.0)
        u0 = np.full(self._m, 1.0)
        self._solver.setup(
            _pattern_like(p_rows, p_cols, (nz, nz)), np.zeros(nz), a_mat, l0, u0,
            verbose=False, polishing=False, warm_starting=True, max_iter=mp.osqp_max_iter,
            eps_abs=1e-4, eps_rel=1e-4, adaptive_rho_interval=25,
        )
        self._qp = FastOsqp(self._solver)
        self._gamma = np.zeros((np_, 2, nc))
        self._qw = np.tile(np.array([mp.q_sideslip, mp.q_yaw_rate]), np_)
        self._diag = np.diag_indices(nc)

    def reset(self) -> None:
        self._solver.warm_start(x=np.zeros(self._nc + 2))

    def solve(
        self, vp: VehicleParams, fp: FeedforwardParams, v_x: float, beta: float, omega: float,
        delta_f: float, omega_ref: float, mu: float, ts: float,
    ) -> MpcOutput:
        mp = self.params
        np_, nc = self._np, self._nc
        a0 = system_matrix(vp, v_x)
        b0 = input_matrix(vp, v_x)
        ad = np.array([[1.0 + a0.m11 * ts, a0.m12 * ts], [a0.m21 * ts, 1.0 + a0.m22 * ts]])
        bm = np.array([0.0, ts / vp.yaw_inertia_kgm2 * 1e3])  # per kN*m
        w = np.array([b0.m11 * delta_f * ts, b0.m21 * delta_f * ts])
        powers = np.empty((np_, 2))
        free = np.empty((np_, 2))
        pb = bm.copy()
        x = np.array([beta, omega])
        for i in range(np_):
            powers[i] = pb
            pb = ad @ pb
            x = ad @ x + w
            free[i] = x
        cum = np.cumsum(powers, axis=0)
        vals = powers[self._g_t]
        last = self._g_last
        vals[last] = cum[self._g_k[last] - nc]
        gamma = self._gamma
        gamma[:] = 0.0
        gamma[self._g_k - 1, :, self._g_j] = vals
        ref = np.array([0.0, omega_ref])
        g2 = gamma.reshape(np_ * 2, nc)
        qw = self._qw
        h = (g2.T * qw) @ g2
        h[self._diag] += mp.r_yaw_moment_per_knm2
        err = (free - ref).reshape(-1)
        q_u = 2.0 * (g2.T @ (qw * err))
        q = np.concatenate([q_u, [0.0, 0.0]])
        px = np.concatenate([2.0 * h[self._pu], [2.0 * mp.slack_weight, 2.0 * mp.slack_weight]])
        self._a_vals[: self._n_gamma_a] = vals.reshape(-1)[self._a_src]
        ax = self._a_vals[self._a_order]
        beta_lim = math.atan(fp.sideslip_limit_factor_s2pm * mu * GRAVITY_MPS2)
        omega_lim = fp.yaw_limit_factor * mu * GRAVITY_MPS2 / v_x
        lims = np.array([beta_lim, omega_lim] * np_)
        fr = free.reshape(-1)
        lo = np.empty(self._m)
        up = np.empty(self._m)
        lo[0 : 4 * np_ : 2] = -lims - fr
        up[0 : 4 * np_ : 2] = _INF
        lo[1 : 4 * np_ : 2] = -_INF
        up[1 : 4 * np_ : 2] = lims - fr
        mmax = mp.max_yaw_moment_nm * 1e-3
        lo[4 * np_ : 4 * np_ + nc] = -mmax
        up[4 * np_ : 4 * np_ + nc] = mmax
        lo[4 * np_ + nc :] = 0.0
        up[4 * np_ + nc :] = _INF
        self._qp.update(q=q, l=lo, u=up, Px=px[self._p_order], Ax=ax)
        status, iters, x = self._qp.solve()
        ok = status == _SOLVED and x is not None and bool(np.all(np.isfinite(x)))
        mz = float(np.clip(x[0], -mmax, mmax)) * 1e3 if ok else 0.0
        return MpcOutput(mz, status, iters, not ok)


def _pattern_like(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> sp.csc_matrix:
    """Explicit pattern with unit diagonal and zeros elsewhere kept as stored entries."""
    data = np.where(rows == cols, 1.0, 0.0)
    mat = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=shape)
    order = (mat.data - 1).astype(np.int64)
    mat.data = data[order]
    return mat
