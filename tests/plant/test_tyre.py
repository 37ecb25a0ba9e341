"""Tyre: Table 1 peak slip angles, odd symmetry, friction bound, Table 2 axle stiffness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_svc.core import MagicFormulaTyre, TyreParams, VehicleParams

from .conftest import A_M, B_M, K_F, K_R, M_KG, G

TYRE = MagicFormulaTyre(TyreParams())
FZ_FRONT = M_KG * G * B_M / (A_M + B_M) / 2.0
FZ_REAR = M_KG * G * A_M / (A_M + B_M) / 2.0
TABLE1_ALPHA2_DEG = {0.2: 1.85, 0.4: 3.70, 0.6: 5.60, 0.8: 7.45, 1.0: 9.30}


def fy(fz, alpha, mu, kappa=0.0, scale=1.0):
    return TYRE.forces(fz, kappa, alpha, mu, scale)[1]


@pytest.mark.parametrize("mu", sorted(TABLE1_ALPHA2_DEG))
def test_peak_slip_angle_matches_table1_alpha2(mu):
    alphas = np.radians(np.linspace(0.0, 20.0, 40001))
    forces = np.array([-fy(FZ_FRONT, a, mu) for a in alphas])
    peak_deg = math.degrees(alphas[int(forces.argmax())])
    print(f"mu={mu}: peak slip {peak_deg:.2f} deg (Table 1 alpha2 {TABLE1_ALPHA2_DEG[mu]})")
    assert abs(peak_deg - TABLE1_ALPHA2_DEG[mu]) <= 0.5
    # The rear tyre at its own static load must be close too.
    forces_r = np.array([-fy(FZ_REAR, a, mu, scale=TyreParams().cornering_scale_rear) for a in alphas])
    assert abs(math.degrees(alphas[int(forces_r.argmax())]) - TABLE1_ALPHA2_DEG[mu]) <= 0.5


@pytest.mark.parametrize(("fz", "scale", "k_axle"), [(FZ_FRONT, 1.0, K_F), (FZ_REAR, None, K_R)])
def test_axle_cornering_stiffness_within_10_percent_of_table2(fz, scale, k_axle):
    scale = TyreParams().cornering_scale_rear if scale is None else scale
    h = 1e-5
    slope = (fy(fz, h, 0.85, scale=scale) - fy(fz, -h, 0.85, scale=scale)) / (2 * h)
    axle = 2.0 * slope
    print(f"axle stiffness {axle:.0f} N/rad vs Table 2 {k_axle:.0f}")
    assert axle < 0.0, "Table 2 sign convention: F_y = k*alpha with k < 0"
    assert abs(axle - k_axle) <= 0.10 * abs(k_axle)


def test_static_loads_used_here_match_vehicle_params():
    v = VehicleParams()
    assert v.static_axle_load_front_n / 2 == pytest.approx(FZ_FRONT)
    assert v.static_axle_load_rear_n / 2 == pytest.approx(FZ_REAR)


slips = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
angles = st.floats(min_value=-1.2, max_value=1.2, allow_nan=False)
loads = st.floats(min_value=0.0, max_value=15_000.0, allow_nan=False)
mus = st.floats(min_value=0.05, max_value=1.2, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(fz=loads, kappa=slips, alpha=angles, mu=mus)
def test_odd_symmetry(fz, kappa, alpha, mu):
    fx1, fy1, _ = TYRE.forces(fz, kappa, alpha, mu)
    fx2, fy2, _ = TYRE.forces(fz, -kappa, -alpha, mu)
    fx3, fy3, _ = TYRE.forces(fz, -kappa, alpha, mu)
    tol = 1e-9 * max(1.0, fz)
    assert fy2 == pytest.approx(-fy1, abs=tol)
    assert fx2 == pytest.approx(-fx1, abs=tol)
    assert fx3 == pytest.approx(-fx1, abs=tol)  # F_x odd in kappa at fixed alpha
    assert fy3 == pytest.approx(fy1, abs=tol)  # F_y even in kappa


@settings(max_examples=200, deadline=None)
@given(fz=loads, kappa=slips, alpha=angles, mu=mus)
def test_force_never_exceeds_mu_fz(fz, kappa, alpha, mu):
    fx, fy_, _ = TYRE.forces(fz, kappa, alpha, mu)
    assert math.hypot(fx, fy_) <= mu * fz * (1.0 + 1e-12) + 1e-9


@settings(max_examples=100, deadline=None)
@given(fz=st.floats(min_value=500.0, max_value=10_000.0), kappa=slips, alpha=angles, mu=mus)
def test_forces_oppose_slip(fz, kappa, alpha, mu):
    fx, fy_, secant = TYRE.forces(fz, kappa, alpha, mu)
    assert fx * kappa >= 0.0
    assert fy_ * alpha <= 0.0
    assert secant >= 0.0


def test_combined_slip_reduces_lateral_force():
    pure = abs(fy(FZ_FRONT, math.radians(4.0), 0.85))
    braking = abs(fy(FZ_FRONT, math.radians(4.0), 0.85, kappa=-0.1))
    assert braking < pure


def test_mu_scaling_is_eq48():
    """F_y(alpha; mu) = mu * F_y(alpha/mu; 1) at zero longitudinal slip (paper eq. (48))."""
    for mu in (0.2, 0.35, 0.85):
        for a_deg in (0.5, 2.0, 5.0, 12.0):
            a = math.radians(a_deg)
            assert fy(FZ_FRONT, a, mu) == pytest.approx(mu * fy(FZ_FRONT, a / mu, 1.0), rel=1e-12)
