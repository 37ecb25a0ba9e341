"""Optimal-preview (MacAdam) driver: least squares vs brute force, straight road, mirror, lane change, determinism.

The reference model here is written out independently of plant_svc.core.driver (positive cornering
stiffness convention, state ordering of our own, scipy's solve_ivp instead of a ZOH matrix
exponential); only Table 2's numbers are shared (conftest).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from hil.core.types import Manoeuvre
from plant_svc.core import PlantParams, Scenario, get_scenario, simulate
from plant_svc.core.driver import PreviewDriver, optimal_steer, preview_markov, preview_responses, profile_gain
from plant_svc.core.manoeuvres import SegmentKind, lane_change_course
from plant_svc.core.params import DriverParams

from .conftest import A_M, B_M, IZ, K_F, K_R, M_KG, straight_scenario

C_F, C_R = -K_F, -K_R  # positive cornering stiffness [N/rad]
# The reference model below has no steering-response delay: compare against the driver's model without it.
MACADAM = DriverParams(model_steer_response_s=0.0, steer_profile_rate_weight_m2prad2=0.0)


def _reference_lateral_position(v, tau, y0, psi0, vy0, r0, d0, u, times):
    """Bicycle (m v̇_y = −(C_f+C_r)/v v_y − (aC_f−bC_r)/v r − m v r + C_f δ, likewise for I_z ṙ) + lag."""

    def rhs(_t, s):
        _y, psi, vy, r, d = s
        vy_dot = (-(C_F + C_R) / v * vy - (A_M * C_F - B_M * C_R) / v * r + C_F * d) / M_KG - v * r
        r_dot = (-(A_M * C_F - B_M * C_R) / v * vy - (A_M**2 * C_F + B_M**2 * C_R) / v * r + A_M * C_F * d) / IZ
        return [v * psi + vy, r, vy_dot, r_dot, (u - d) / tau]

    sol = solve_ivp(rhs, (0.0, times[-1]), [y0, psi0, vy0, r0, d0], t_eval=times, rtol=1e-10, atol=1e-12)
    return sol.y[0]


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    v=st.floats(8.0, 35.0),
    y0=st.floats(-1.0, 1.0),
    psi0=st.floats(-0.05, 0.05),
    r0=st.floats(-0.2, 0.2),
    d0=st.floats(-0.03, 0.03),
    y_target=st.floats(-2.0, 2.0),
    curvature=st.floats(-0.01, 0.01),
)
def test_least_squares_steer_matches_brute_force_search(v, y0, psi0, r0, d0, y_target, curvature):
    params = MACADAM
    preview_s, n = 0.5, params.preview_points
    times = preview_s / n * np.arange(1, n + 1)
    y_ref = y_target + 0.5 * curvature * (v * times) ** 2
    vy0 = 0.3 * r0
    phi, g = preview_responses(params, v, preview_s, n)
    state = np.array([y0, psi0, vy0, r0, d0, d0])
    u_star = optimal_steer(y_ref, phi @ state, g)

    free = _reference_lateral_position(v, params.steer_lag_s, y0, psi0, vy0, r0, d0, 0.0, times)
    step = _reference_lateral_position(v, params.steer_lag_s, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, times)

    def cost(u):
        return float(np.sum((y_ref - free - step * u) ** 2))

    # Two-stage grid search on the independent model's response (linear: free + u·step, checked
    # below at the optimum by a direct integration), coarse over ±5 rad, then fine around the best.
    coarse = np.linspace(-5.0, 5.0, 2001)
    u0 = coarse[int(np.argmin([cost(u) for u in coarse]))]
    fine = np.linspace(u0 - 0.005, u0 + 0.005, 1001)
    u_bf = fine[int(np.argmin([cost(u) for u in fine]))]
    assert u_star == pytest.approx(u_bf, abs=2e-5)
    direct = _reference_lateral_position(v, params.steer_lag_s, y0, psi0, vy0, r0, d0, u_bf, times)
    np.testing.assert_allclose(direct, free + step * u_bf, atol=1e-8)


def test_model_free_response_matches_independent_integration():
    params = MACADAM
    v, preview_s, n = 22.0, 0.5, params.preview_points
    times = preview_s / n * np.arange(1, n + 1)
    phi, g = preview_responses(params, v, preview_s, n)
    s0 = (0.3, 0.02, -0.1, 0.15, 0.01)
    y_free = phi @ np.array([*s0, s0[4]])
    np.testing.assert_allclose(y_free, _reference_lateral_position(v, 0.1, *s0, 0.0, times), atol=1e-8)
    y_step = _reference_lateral_position(v, 0.1, 0, 0, 0, 0, 0, 1.0, times)
    np.testing.assert_allclose(g, y_step, atol=1e-8)
    assert np.all(np.diff(g) > 0.0)  # a left steer moves the car left, monotonically at first


def test_straight_road_holds_exactly_zero_steer():
    result = simulate(straight_scenario(25.0, duration_s=3.0))
    assert np.all(result.log.delta_sw_rad == 0.0)
    assert np.all(result.log.y_m == 0.0)


@pytest.mark.parametrize("offset_m", [0.5, -0.5])
def test_offset_car_steers_back_towards_the_line(offset_m):
    driver = PreviewDriver(DriverParams(), 0.001)
    driver.reset(straight_scenario(20.0), 20.0)
    for k in range(50):
        driver.step(k * 0.001, 20.0 * k * 0.001, offset_m, 0.0, 20.0)
    assert math.copysign(1.0, driver.steer_target_rad) == -math.copysign(1.0, offset_m)
    assert math.copysign(1.0, driver.steer_wheel_rad) == -math.copysign(1.0, offset_m)


def test_mirrored_course_gives_mirrored_run():
    sc = get_scenario("hdlc")
    a = simulate(sc, entry_speed_mps=60 / 3.6, noise=False)
    b = simulate(sc.mirrored(), entry_speed_mps=60 / 3.6, noise=False)
    assert a.status.passed and b.status.passed
    np.testing.assert_allclose(b.log.x_m, a.log.x_m, atol=1e-9)
    np.testing.assert_allclose(b.log.y_m, -a.log.y_m, atol=1e-9)
    np.testing.assert_allclose(b.log.delta_sw_rad, -a.log.delta_sw_rad, atol=1e-9)


def _single_lane_change(v_kmh: float) -> Scenario:
    # 3.5 m lateral offset, cosine blend over 50 m (0.2 g at 60 km/h): a gentle, feasible change.
    course = lane_change_course(((0.0, 15.0, -1.5, 1.5), (65.0, 200.0, 2.0, 5.0)), transition=SegmentKind.COSINE_BLEND)
    return Scenario(
        name="single_lane_change",
        manoeuvre=Manoeuvre.NONE,
        course=course,
        entry_speed_mps=v_kmh / 3.6,
        mu=0.85,
        preview_s=0.5,
    )


def _lane_change_errors(model: str) -> tuple[float, float]:
    sc = _single_lane_change(60.0)
    log = simulate(sc, params=PlantParams(driver=DriverParams(model=model, path="course"))).log
    y_ref = np.array([sc.course.y_ref(x) for x in log.x_m])
    overshoot = float(np.max(log.y_m[log.x_m > 65.0]) - 3.5)
    return overshoot, float(np.max(np.abs(log.y_m - y_ref)))


def test_single_lane_change_at_60_kmh_has_small_overshoot():
    overshoot, max_dev = _lane_change_errors("optimal_preview")
    # Bound: overshoot below 1 % of the 3.5 m offset, tracking error below 5 cm (measured 1.7 / 1.7 cm).
    assert overshoot < 0.035
    assert max_dev < 0.05
    _, sp_dev = _lane_change_errors("single_point")
    assert max_dev < sp_dev  # the model-based driver tracks better than the single-point law


def test_optimal_preview_is_deterministic():
    sc = get_scenario("slalom")
    a = simulate(sc, entry_speed_mps=60 / 3.6, duration_s=4.0, noise=True, seed=3)
    b = simulate(sc, entry_speed_mps=60 / 3.6, duration_s=4.0, noise=True, seed=3)
    for name in a.log.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a.log, name), getattr(b.log, name))


def test_single_point_model_still_selectable_and_completes_iso3888_1_at_60():
    params = PlantParams(driver=DriverParams(model="single_point"))
    result = simulate(get_scenario("hdlc"), params=params, entry_speed_mps=60 / 3.6)
    assert result.status.passed, result.status
    default = simulate(get_scenario("hdlc"), entry_speed_mps=60 / 3.6)
    assert not np.array_equal(result.log.delta_sw_rad, default.log.delta_sw_rad)


def test_planned_path_is_the_default_and_the_course_line_still_selectable():
    sc = get_scenario("hdlc")
    centre = simulate(sc, params=PlantParams(driver=DriverParams(path="course")), entry_speed_mps=60 / 3.6)
    planned = simulate(sc, entry_speed_mps=60 / 3.6)
    # The minimum-curvature line needs less lateral acceleration than the lane centres.
    assert np.abs(planned.log.a_y_mps2).max() < np.abs(centre.log.a_y_mps2).max()


@pytest.mark.parametrize(
    ("field", "value"),
    [("model", "macadam"), ("path", "racing"), ("preview_points", 0), ("model_cornering_stiffness_front_npr", 1.0)],
)
def test_driver_params_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        DriverParams(**{field: value})



@settings(max_examples=30, deadline=None, derandomize=True)
@given(v=st.floats(8.0, 35.0), w=st.floats(0.01, 30.0), d_now=st.floats(-0.03, 0.03))
def test_steer_profile_first_move_matches_augmented_least_squares(v, w, d_now):
    # Independent: the pulse responses of the solve_ivp bicycle (held target on one interval), and
    # numpy's lstsq on the stacked system [G; √w·D] u = [e; √w·(δ_now, 0, …)].
    preview_s, n = 0.5, 10
    h = preview_s / n
    times = h * np.arange(1, n + 1)
    step = _reference_lateral_position(v, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, np.concatenate([[0.0], times]))
    pulse = np.diff(step)  # response at t_i to a unit target on [0, h): step(t_i) − step(t_i − h)
    g_ref = np.zeros((n, n))
    for i in range(n):
        for k in range(i + 1):
            g_ref[i, k] = pulse[i - k]
    np.testing.assert_allclose(preview_markov(MACADAM, v, preview_s, n), g_ref, atol=1e-8)
    rng = np.random.default_rng(int(v * 1000))
    e = rng.normal(0.0, 0.3, n)
    d = np.eye(n) - np.eye(n, k=-1)
    target = np.zeros(n)
    target[0] = d_now
    stacked = np.vstack([g_ref, math.sqrt(w) * d])
    u_ls = np.linalg.lstsq(stacked, np.concatenate([e, math.sqrt(w) * target]), rcond=None)[0]
    k_e, k_d = profile_gain(preview_markov(MACADAM, v, preview_s, n), w)
    assert float(k_e @ e + k_d * d_now) == pytest.approx(u_ls[0], abs=1e-7)


def _body_clearance_along_run(log, cones, cone_r=0.10, front=2.25, rear=2.65, half_w=0.925):
    """Smallest cone-edge-to-body-side distance over a run (exact rotation by the logged ψ)."""
    x, y, psi = log.x_m, log.y_m, log.psi_rad
    c, s = np.cos(psi), np.sin(psi)
    worst = math.inf
    for cx, cy in cones:
        lx = (cx - x) * c + (cy - y) * s
        ly = -(cx - x) * s + (cy - y) * c
        beside = (lx >= -rear - cone_r) & (lx <= front + cone_r)
        if beside.any():
            worst = min(worst, float(np.min(np.abs(ly[beside]) - half_w - cone_r)))
    return worst


@pytest.mark.parametrize("v_kmh", [60.0, 75.0])
def test_default_driver_keeps_the_whole_body_inside_iso3888_1_lanes(v_kmh):
    # The passive car, noise on: the default driver follows the planned clearance line so closely
    # that the body keeps a positive clearance from every cone, including lane A's exit cones
    # (the centre-line driver touched them at every speed from 60 km/h with a controller on).
    sc = get_scenario("hdlc")
    result = simulate(sc, entry_speed_mps=v_kmh / 3.6)
    assert result.status.passed, result.status
    assert _body_clearance_along_run(result.log, sc.course.cones) > 0.01
    centre = simulate(sc, params=PlantParams(driver=DriverParams(path="course")), entry_speed_mps=v_kmh / 3.6)
    assert _body_clearance_along_run(result.log, sc.course.cones) > _body_clearance_along_run(
        centre.log, sc.course.cones
    )
