"""Torque allocation QP (55)-(59): convexity, box feasibility, tracking of feasible requests, fallback."""

import math

import numpy as np
import pytest
from ctrl_testlib import LW, A, B
from hypothesis import given, settings
from hypothesis import strategies as st

from controller_svc.core.allocation import TorqueAllocator, motor_torque_limit, slip_weight
from controller_svc.core.config import AllocationParams, MotorParams, VehicleParams

VP, MP, AP = VehicleParams(), MotorParams(), AllocationParams()
R = VP.tyre_radius_m


def _levers(steer):
    fl, fr, rl, rr = steer
    return np.array([
        A * math.sin(fl) - LW / 2 * math.cos(fl), A * math.sin(fr) + LW / 2 * math.cos(fr),
        -B * math.sin(rl) - LW / 2 * math.cos(rl), -B * math.sin(rr) + LW / 2 * math.cos(rr),
    ])


def _boxes(ws, fz, mu):
    ub = []
    for w, f in zip(ws, fz, strict=True):
        t = 1000.0 if abs(w) <= 60.0 else 60000.0 / abs(w)
        ub.append(min(t / R, mu * f))
    return -np.array(ub), np.array(ub)


def test_motor_envelope_constant_torque_then_power():
    assert motor_torque_limit(MP, 0.0) == 1000.0
    assert motor_torque_limit(MP, 60.0) == 1000.0
    assert motor_torque_limit(MP, 120.0) == pytest.approx(500.0)
    assert motor_torque_limit(MP, -200.0) == pytest.approx(300.0)


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.0, 3.0))
def test_slip_weight_positive_so_qp_convex(s):
    assert slip_weight(AP, s) > 0.0
    assert slip_weight(AP, s) == slip_weight(AP, -s)


def test_slip_weight_matches_eq58_away_from_smoothed_break():
    assert slip_weight(AP, 0.1) == pytest.approx(0.004 * 0.1 + 0.0008, rel=1e-6)
    assert slip_weight(AP, -0.35) == pytest.approx(0.006 * 0.35 - 0.0002, rel=1e-6)
    assert slip_weight(AP, 0.8) == pytest.approx(0.02 * 0.8 - 0.0072, rel=1e-9)
    # the smoothed step is continuous: no jump between neighbouring slips around 0.2
    xs = np.linspace(0.15, 0.25, 2001)
    assert np.max(np.abs(np.diff([slip_weight(AP, x) for x in xs]))) < 2e-5


quad = st.tuples(*(st.floats(-0.3, 0.3) for _ in range(4)))


@settings(max_examples=150, deadline=None)
@given(
    fx=st.floats(-20000, 20000), mz=st.floats(-8000, 8000),
    fz=st.tuples(*(st.floats(0.0, 9000.0) for _ in range(4))), mu=st.floats(0.05, 1.2),
    slip=quad, ws=st.tuples(*(st.floats(-240, 240) for _ in range(4))),
    df=st.floats(-0.5, 0.5), dr=st.floats(-0.1, 0.1),
)
def test_solution_always_inside_both_boxes(fx, mz, fz, mu, slip, ws, df, dr):
    alloc = TorqueAllocator(AP)
    res = alloc.solve(VP, MP, 1000.0, fx, mz, (df, df, dr, dr), fz, slip, ws, mu)
    lo, hi = _boxes(ws, fz, mu)
    f = np.array(res.force_n)
    assert np.all(np.isfinite(f))
    assert np.all(f >= lo - 1e-9) and np.all(f <= hi + 1e-9)
    assert np.all(np.abs(res.torque_nm) <= 1000.0 + 1e-9)


@settings(max_examples=150, deadline=None)
@given(
    frac=st.tuples(*(st.floats(-0.8, 0.8) for _ in range(4))),
    fz=st.tuples(*(st.floats(2500.0, 7000.0) for _ in range(4))), mu=st.floats(0.3, 1.0),
    slip=st.tuples(*(st.floats(-0.15, 0.15) for _ in range(4))),
    df=st.floats(-0.3, 0.3), dr=st.floats(-0.1, 0.1),
)
def test_feasible_requests_are_matched_within_1_percent(frac, fz, mu, slip, df, dr):
    ws = (70.0, 70.0, 70.0, 70.0)
    _lo, hi = _boxes(ws, fz, mu)
    u = np.array(frac) * hi  # a strictly interior feasible force set
    steer = (df, df, dr, dr)
    fx, mz = float(u.sum()), float(_levers(steer) @ u)
    res = TorqueAllocator(AP).solve(VP, MP, 1000.0, fx, mz, steer, fz, slip, ws, mu)
    assert not res.fallback
    assert abs(res.fx_achieved_n - fx) <= 0.01 * abs(fx) + 5.0
    mz_true = float(_levers(steer) @ np.array(res.force_n))
    assert abs(mz_true - mz) <= 0.01 * abs(mz) + 5.0


def test_fallback_engages_when_solver_fails(monkeypatch):
    alloc = TorqueAllocator(AP)
    # status 7: not DAQP's optimal exitflag (1)
    monkeypatch.setattr(alloc, "_solve_qp", lambda h, g, lo, hi: (7, 1, np.array([np.nan] * 4)))
    fz = (4000.0, 4000.0, 4000.0, 4000.0)
    ws = (70.0,) * 4
    res = alloc.solve(VP, MP, 1000.0, 3000.0, 1500.0, (0.0,) * 4, fz, (0.0,) * 4, ws, 0.9)
    assert res.fallback and res.status == 7
    lo, hi = _boxes(ws, fz, 0.9)
    f = np.array(res.force_n)
    assert np.all(f >= lo - 1e-9) and np.all(f <= hi + 1e-9)
    assert res.fx_achieved_n == pytest.approx(3000.0, rel=0.02)
    assert res.mz_achieved_nm == pytest.approx(1500.0, rel=0.02)


def test_hard_case_is_solved_exactly_without_fallback():
    """The case that exhausted a 10-iteration OSQP: the active-set solver needs no iteration limit tuning."""
    alloc = TorqueAllocator(AllocationParams(osqp_max_iter=10, osqp_eps=1e-9))
    res = alloc.solve(VP, MP, 1000.0, 9000.0, 4000.0, (0.2, 0.2, -0.05, -0.05), (3000.0, 6000.0, 2500.0, 5500.0),
                      (0.1, -0.05, 0.2, 0.0), (70.0,) * 4, 0.8)
    assert res.status == 1 and not res.fallback
    lo, hi = _boxes((70.0,) * 4, (3000.0, 6000.0, 2500.0, 5500.0), 0.8)
    assert np.all(np.array(res.force_n) >= lo - 1e-9) and np.all(np.array(res.force_n) <= hi + 1e-9)


def test_infeasible_request_saturates_towards_it():
    fz = (2000.0,) * 4
    res = TorqueAllocator(AP).solve(VP, MP, 1000.0, 0.0, 50000.0, (0.0,) * 4, fz, (0.0,) * 4, (70.0,) * 4, 0.5)
    f = np.array(res.force_n)
    # maximum moment with F_x = 0: right wheels +1000 N, left -1000 N (mu F_z)
    assert f[1] == pytest.approx(1000.0, rel=1e-3) and f[0] == pytest.approx(-1000.0, rel=1e-3)
