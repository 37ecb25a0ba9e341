"""DycMpc hands OSQP the condensed QP of its docstring: checked against a dense QP built from the definitions.

The reference uses ctrl_testlib's independent A0/B0 and builds Gamma term by term from matrix powers
(x_k = A_d^k x_0 + sum_{t<k} A_d^(k-1-t) (b M_min(t, Nc-1) + w)), so it shares no index bookkeeping with the core.
"""

from __future__ import annotations

import math
from unittest import mock

import numpy as np
import osqp
import pytest
from ctrl_testlib import IZ, G, a0, b0
from hypothesis import given, settings
from hypothesis import strategies as st

from controller_svc.core.config import FeedforwardParams, MpcParams, VehicleParams
from controller_svc.core.mpc import DycMpc

HORIZONS = ((20, 15), (20, 20), (10, 1), (12, 5), (2, 2))


def _mpc_with_pattern(mp: MpcParams):
    """A DycMpc, the P and A patterns it set OSQP up with, and a log of every update it sends."""
    seen, updates = {}, []
    setup = osqp.OSQP.setup

    def spy(self, P, q, A, l, u, **kw):  # noqa: E741
        seen["P"], seen["A"] = P.copy(), A.copy()
        return setup(self, P, q, A, l, u, **kw)

    with mock.patch.object(osqp.OSQP, "setup", spy):
        mpc = DycMpc(mp)
    send = mpc._qp.update

    def record(**kw):
        updates.append({k: np.array(v, copy=True) for k, v in kw.items()})
        send(**kw)

    mpc._qp.update = record
    return mpc, seen["P"], seen["A"], updates


def _reference_qp(mp, fp, v, beta, omega, delta_f, omega_ref, mu, ts):
    np_, nc = mp.prediction_horizon, mp.control_horizon
    nz = nc + 2
    ad = np.eye(2) + a0(v) * ts
    bm = np.array([0.0, ts / IZ * 1e3])
    w = b0(v) @ np.array([delta_f, 0.0]) * ts
    x, free = np.array([beta, omega]), []
    for _ in range(np_):
        x = ad @ x + w
        free.append(x)
    gamma = np.zeros((np_, 2, nc))
    for k in range(1, np_ + 1):
        for t in range(k):
            gamma[k - 1, :, min(t, nc - 1)] += np.linalg.matrix_power(ad, k - 1 - t) @ bm
    g = gamma.reshape(2 * np_, nc)
    qd = np.tile([mp.q_sideslip, mp.q_yaw_rate], np_)
    fr = np.concatenate(free)
    err = fr - np.tile([0.0, omega_ref], np_)
    p = np.zeros((nz, nz))
    p[:nc, :nc] = 2.0 * (g.T @ np.diag(qd) @ g + mp.r_yaw_moment_per_knm2 * np.eye(nc))
    p[nc, nc] = p[nc + 1, nc + 1] = 2.0 * mp.slack_weight
    q = np.concatenate([2.0 * g.T @ (qd * err), [0.0, 0.0]])
    lims = np.tile([math.atan(fp.sideslip_limit_factor_s2pm * mu * G), fp.yaw_limit_factor * mu * G / v], np_)
    a = np.zeros((4 * np_ + nz, nz))
    lo, up = np.empty(4 * np_ + nz), np.empty(4 * np_ + nz)
    for r in range(2 * np_):  # state r = (k, comp): x + sigma >= -lim, x - sigma <= lim
        comp = r % 2
        a[2 * r, :nc] = a[2 * r + 1, :nc] = g[r]
        a[2 * r, nc + comp], a[2 * r + 1, nc + comp] = 1.0, -1.0
        lo[2 * r], up[2 * r] = -lims[r] - fr[r], np.inf
        lo[2 * r + 1], up[2 * r + 1] = -np.inf, lims[r] - fr[r]
    a[4 * np_ :, :] = np.eye(nz)
    mmax = mp.max_yaw_moment_nm * 1e-3
    lo[4 * np_ :] = [-mmax] * nc + [0.0, 0.0]
    up[4 * np_ :] = [mmax] * nc + [np.inf, np.inf]
    return p, q, a, lo, up


def _close(actual, ref):
    finite = np.isfinite(ref)
    assert np.array_equal(finite, np.isfinite(actual)) and np.array_equal(actual[~finite], ref[~finite])
    scale = max(1.0, float(np.abs(ref[finite]).max()))
    np.testing.assert_allclose(actual[finite], ref[finite], rtol=1e-12, atol=1e-12 * scale)


@settings(max_examples=60, deadline=None)
@given(
    horizons=st.sampled_from(HORIZONS), v=st.floats(3.0, 60.0), beta=st.floats(-0.15, 0.15),
    omega=st.floats(-1.0, 1.0), delta_f=st.floats(-0.15, 0.15), omega_ref=st.floats(-1.0, 1.0),
    mu=st.floats(0.1, 1.2), ts=st.sampled_from((0.01, 0.005, 0.02)),
)
def test_the_qp_sent_to_osqp_is_the_condensed_mpc(horizons, v, beta, omega, delta_f, omega_ref, mu, ts):
    mp = MpcParams(prediction_horizon=horizons[0], control_horizon=horizons[1])
    vp, fp = VehicleParams(), FeedforwardParams()
    mpc, p_pat, a_pat, updates = _mpc_with_pattern(mp)
    for _ in range(2):  # the second cycle reuses every preallocated buffer
        mpc.solve(vp, fp, v, beta, omega, delta_f, omega_ref, mu, ts)
    sent = updates[-1]
    p_ref, q_ref, a_ref, lo_ref, up_ref = _reference_qp(mp, fp, v, beta, omega, delta_f, omega_ref, mu, ts)
    p_pat.data, a_pat.data = sent["Px"], sent["Ax"]
    _close(p_pat.toarray(), np.triu(p_ref))
    _close(a_pat.toarray(), a_ref)
    _close(sent["q"], q_ref)
    _close(sent["l"], lo_ref)
    _close(sent["u"], up_ref)


@pytest.mark.parametrize(("v", "omega"), [(8.0, 0.3), (20.8, 0.3), (40.0, 0.1), (15.0, 0.6)])
def test_the_moment_is_the_first_input_of_the_solution_clipped(v, omega):
    mp = MpcParams()
    mpc = DycMpc(mp)
    got = {}
    solve = mpc._qp.solve

    def spy():
        got["res"] = solve()
        return got["res"]

    mpc._qp.solve = spy
    out = mpc.solve(VehicleParams(), FeedforwardParams(), v, 0.02, omega, 0.03, 0.1, 0.8, 0.01)
    assert out.status == int(osqp.SolverStatus.OSQP_SOLVED) and not out.failed
    mmax = mp.max_yaw_moment_nm * 1e-3  # the QP works in kN*m
    assert out.delta_mz_nm == min(max(float(got["res"].x[0]), -mmax), mmax) * 1e3
