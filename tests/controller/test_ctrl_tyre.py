"""Tyre slip zones (46)-(48) against Table 1, and the acceleration-based force estimate (42)-(45)."""

import math

import numpy as np
import pytest
from ctrl_testlib import G, M
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from controller_svc.core.config import TyreModelParams, VehicleParams
from controller_svc.core.tyre_forces import FilteredDifference, lateral_forces, slip_ratios, vertical_loads
from controller_svc.core.tyre_zones import TyreZones, lateral_force

TABLE1 = {0.2: (0.45, 1.85), 0.4: (0.80, 3.70), 0.6: (1.15, 5.60), 0.8: (1.50, 7.45), 1.0: (1.90, 9.30)}


def _independent_zones(mu):
    """alpha_1, alpha_2 (deg) by scipy root finding on eq. (46)-(48) at s = 0, F_z irrelevant."""
    bb, cc, ee = 7.098, 2.216, 1.009

    def f(alpha):
        x = bb * alpha / mu
        return mu * math.sin(cc * math.atan(x - ee * (x - math.atan(x))))

    def df(alpha, h=1e-7):
        return (f(alpha + h) - f(alpha - h)) / (2 * h)

    a2 = brentq(df, 1e-4, 0.5)
    a1 = brentq(lambda a: df(a) / df(0.0) - 0.8, 1e-5, a2)
    return math.degrees(a1), math.degrees(a2)


@pytest.mark.parametrize("mu", [0.6, 0.8, 1.0])
def test_zone_boundaries_match_table1_within_0p1_deg(mu):
    zones = TyreZones(TyreModelParams())
    a1, a2 = math.degrees(zones.alpha1(mu)), math.degrees(zones.alpha2(mu))
    t1, t2 = TABLE1[mu]
    assert abs(a1 - t1) <= 0.1
    assert abs(a2 - t2) <= 0.1
    i1, i2 = _independent_zones(mu)
    assert a1 == pytest.approx(i1, abs=1e-4)
    assert a2 == pytest.approx(i2, abs=1e-4)


def test_peak_force_is_mu_times_dy():
    tp = TyreModelParams()
    zones = TyreZones(tp)
    fz = 4500.0
    for mu in (0.35, 0.85):
        d_y = -9.742 * 4.5**2 + 1056 * 4.5
        assert lateral_force(tp, zones.alpha2(mu), 0.0, fz, mu) == pytest.approx(mu * d_y, rel=1e-6)


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.5, 0.5), st.floats(500, 9000), st.floats(0.1, 1.2))
def test_lateral_force_odd_in_alpha_and_bounded(alpha, slip, fz, mu):
    tp = TyreModelParams()
    f = lateral_force(tp, alpha, slip, fz, mu)
    assert lateral_force(tp, -alpha, slip, fz, mu) == pytest.approx(-f, abs=1e-9)
    assert abs(f) <= mu * (-9.742 * (fz / 1e3) ** 2 + 1056 * fz / 1e3) + 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(-8, 8), st.floats(-9, 9))
def test_vertical_loads_sum_to_weight(ax, ay):
    fz = vertical_loads(VehicleParams(), ax, ay)
    if min(fz) > 0.0:
        assert sum(fz) == pytest.approx(M * G, rel=1e-9)


def test_lateral_forces_sum_to_m_ay_and_yaw_moment():
    vp = VehicleParams()
    fz = vertical_loads(vp, 0.0, 4.0)
    fy = lateral_forces(vp, 4.0, 2.0, fz)
    assert sum(fy) == pytest.approx(M * 4.0 + M * (1.65 * 1.4 - 1.4 * 1.65) / 3.05 * 2.0, rel=1e-9)
    # front axle share of a pure yaw acceleration: m_f a omega_dot - m_r b omega_dot, m_f = M b / L
    fy0 = lateral_forces(vp, 0.0, 1.0, fz)
    assert (fy0[0] + fy0[1]) * 1.4 - (fy0[2] + fy0[3]) * 1.65 == pytest.approx(
        M * 1.65 / 3.05 * 1.4**2 + M * 1.4 / 3.05 * 1.65**2, rel=1e-9
    )


def test_filtered_difference_tracks_ramp_and_attenuates_noise():
    rng = np.random.default_rng(1)
    est = FilteredDifference()
    dt, tau, slope = 0.01, 0.03, 0.8
    out = [est.update(slope * k * dt, dt, tau) for k in range(200)]
    assert out[-1] == pytest.approx(slope, rel=1e-3)
    sigma = math.radians(math.sqrt(0.37))  # Table 3 yaw-rate noise (variance in (deg/s)^2)
    est.reset()
    noisy = [est.update(float(rng.normal(0, sigma)), dt, tau) for _ in range(5000)]
    raw = np.diff(rng.normal(0, sigma, 5000)) / dt
    assert np.std(noisy[10:]) < 0.35 * np.std(raw)


def test_slip_ratio_guarded_at_standstill():
    s = slip_ratios((0.0, 1.0, -1.0, 1e6), 0.0, 0.33, 1.0)
    assert s[0] == 0.0 and 0.0 < s[1] <= 1.0 and -1.0 <= s[2] < 0.0 and s[3] == 1.0
    s2 = slip_ratios((25 / 0.33,) * 4, 25.0, 0.33, 1.0)
    assert all(abs(x) < 1e-12 for x in s2)
