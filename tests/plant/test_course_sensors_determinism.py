"""Driver on ISO 3888-1 (passive limit), geometry of the courses, sensors, determinism, params."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from plant_svc.core import (
    SCENARIOS,
    ActuatorCommands,
    Plant,
    PlantParams,
    SensorParams,
    TyreParams,
    VehicleParams,
    get_scenario,
    passthrough_commands,
    simulate,
)
from plant_svc.core.manoeuvres import footprint_hits
from plant_svc.core.params import DriverParams

from .conftest import straight_scenario

W = 1.85


def test_iso3888_1_passive_passes_at_60_and_has_a_limit():
    sc = get_scenario("hdlc")
    ok = simulate(sc, entry_speed_mps=60 / 3.6).status
    assert ok.passed, ok
    limit = None
    for v_kmh in range(65, 151, 5):
        status = simulate(sc, entry_speed_mps=v_kmh / 3.6, stop_on_failure=True).status
        if not status.passed:
            limit = v_kmh
            break
    print(f"ISO 3888-1 passive (pass-through) limit: passes at {limit - 5} km/h, fails at {limit} km/h")
    assert limit is not None and limit <= 150


def test_spin_is_detected():
    status = simulate(get_scenario("slalom"), entry_speed_mps=85 / 3.6).status
    assert status.spun and not status.passed


@pytest.mark.parametrize(
    ("name", "widths", "centres"),
    [
        (
            "hdlc",
            (1.1 * W + 0.25, 1.2 * W + 0.25, 1.3 * W + 0.25),
            (0.0, -(1.1 * W + 0.25) / 2 + 3.5 + (1.2 * W + 0.25) / 2),
        ),
        ("iso3888_2", (1.1 * W + 0.25, W + 1.0, 3.0), (0.0, (1.1 * W + 0.25) / 2 + 1.0 + (W + 1.0) / 2)),
    ],
)
def test_lane_geometry_follows_design_section_9(name, widths, centres):
    lanes = get_scenario(name).course.lanes
    assert tuple(round(lane.width_m, 9) for lane in lanes) == tuple(round(w, 9) for w in widths)
    assert lanes[0].centre_m == pytest.approx(centres[0])
    assert lanes[1].centre_m == pytest.approx(centres[1])
    lengths = [lane.x1_m - lane.x0_m for lane in lanes]
    gaps = [b.x0_m - a.x1_m for a, b in itertools.pairwise(lanes)]
    assert lengths == ([15.0, 25.0, 15.0] if name == "hdlc" else [12.0, 11.0, 12.0])
    assert gaps == ([30.0, 25.0] if name == "hdlc" else [13.5, 12.5])
    course = get_scenario(name).course
    for lane in lanes:
        assert course.y_ref(0.5 * (lane.x0_m + lane.x1_m)) == pytest.approx(lane.centre_m)


def test_paper_defaults_in_registry():
    assert SCENARIOS["slalom"].entry_speed_mps * 3.6 == pytest.approx(75.0)
    assert SCENARIOS["slalom"].preview_s == 0.65 and SCENARIOS["slalom"].mu == 0.85
    assert SCENARIOS["hdlc"].entry_speed_mps * 3.6 == pytest.approx(90.0) and SCENARIOS["hdlc"].preview_s == 0.5
    assert SCENARIOS["ldlc"].entry_speed_mps * 3.6 == pytest.approx(50.0) and SCENARIOS["ldlc"].mu == 0.35
    with pytest.raises(KeyError):
        get_scenario("nope")


def test_footprint_against_hand_geometry():
    cones = ((0.0, 1.0), (3.0, 0.0), (10.0, 0.0))
    # Car heading +x at the origin, 2.25 m front, 2.65 m rear, 0.925 m half width.
    kw = dict(front_m=2.25, rear_m=2.65, half_width_m=0.925, cone_radius_m=0.0)
    assert footprint_hits(0.0, 0.0, 0.0, cones, **kw) == []  # (0, 1) is 0.075 m outside the side
    assert footprint_hits(0.0, 0.1, 0.0, cones, **kw) == [0]
    # Rotated 90° left, the car's front points at +y: the cone at (0, 1) is now within its length.
    assert footprint_hits(0.0, 0.0, math.pi / 2, cones, **kw) == [0]
    assert footprint_hits(1.0, 0.0, 0.0, cones, **kw) == [1]


def test_same_seed_bit_identical_different_seed_differs():
    sc = get_scenario("slalom")
    a = simulate(sc, seed=7, noise=True, duration_s=4.0)
    b = simulate(sc, seed=7, noise=True, duration_s=4.0)
    c = simulate(sc, seed=8, noise=True, duration_s=4.0)
    for name in a.log.__dataclass_fields__:
        assert np.array_equal(getattr(a.log, name), getattr(b.log, name)), name
    assert not np.array_equal(a.log.sensor_beta_rad, c.log.sensor_beta_rad)
    # Noise enters only the measurements. Pass-through reads only noise-free channels (driver,
    # wheel speeds), so the true trajectory must not depend on the seed at all.
    assert np.array_equal(a.log.y_m, c.log.y_m)


def test_noise_statistics_match_table3_variances():
    plant = Plant(scenario=straight_scenario(20.0))
    plant.reset(entry_speed_mps=20.0, noise=True, seed=3)
    samples = [plant.sensors() for _ in range(20_000)]
    beta = np.degrees([s.beta_rad for s in samples])
    r = np.degrees([s.yaw_rate_radps for s in samples])
    ay = np.array([s.a_y_mps2 for s in samples]) / 9.81
    assert np.var(beta) == pytest.approx(0.035, rel=0.05)
    assert np.var(r) == pytest.approx(0.37, rel=0.05)
    assert np.var(ay) == pytest.approx(0.022, rel=0.05)
    assert abs(np.mean(beta)) < 0.01


def test_noise_off_is_exact_and_mu_estimate_bias_clips():
    plant = Plant(scenario=straight_scenario(20.0, mu=0.85))
    plant.reset(entry_speed_mps=20.0, noise=False, mu_est_bias=0.1)
    s = plant.sensors()
    assert s.beta_rad == 0.0 and s.yaw_rate_radps == 0.0 and s.v_x_mps == 20.0
    assert s.mu_est == pytest.approx(0.95)
    plant.reset(entry_speed_mps=20.0, noise=False, mu_est_bias=0.5)
    assert plant.sensors().mu_est == 1.2
    plant.reset(entry_speed_mps=20.0, noise=False, mu_est_bias=-2.0)
    assert plant.sensors().mu_est == 0.0
    assert not plant.sensors().saturated


def test_sensor_values_clamped_to_can_ranges_with_flag():
    plant = Plant(scenario=straight_scenario(20.0))
    plant.reset(entry_speed_mps=20.0, noise=False)
    plant.vehicle.r = math.radians(300.0)
    plant.vehicle.omega[1] = 400.0
    s = plant.sensors()
    assert s.yaw_rate_radps == pytest.approx(math.radians(160.0))
    assert s.wheel_speed_radps[1] == 240.0
    assert s.saturated and {"yaw_rate", "wheel_speed_FR"} <= s.saturated_signals


def test_passthrough_commands_follow_the_variable_ratio_law():
    plant = Plant(PlantParams(), straight_scenario(20.0))
    plant.reset(entry_speed_mps=20.0, noise=False)
    plant.driver.steer_wheel_rad = math.radians(40.0)
    c = passthrough_commands(plant.sensors(), plant.params)
    # 72 km/h is inside the 40-90 km/h transition zone of eq. (9): i_w between i_min 18.55 and i_max 21.5.
    ratio = math.radians(40.0) / c.steer_rad[0]
    assert 18.55 < ratio < 21.5
    assert c.steer_rad[1] == c.steer_rad[0] and c.steer_rad[2:] == (0.0, 0.0)


def test_passthrough_commands():
    params = PlantParams(driver=DriverParams(steering_ratio_law=None))
    plant = Plant(params, straight_scenario(20.0))
    plant.reset(entry_speed_mps=20.0, noise=False)
    plant.driver.steer_wheel_rad = math.radians(32.0)
    plant.driver.accel_req_mps2 = 1.0
    c = passthrough_commands(plant.sensors(), params)
    assert c.steer_rad == pytest.approx((math.radians(2.0), math.radians(2.0), 0.0, 0.0))
    assert c.torque_nm == pytest.approx((1830.0 * 1.0 * 0.33 / 4,) * 4)
    plant.driver.accel_req_mps2 = 10.0
    plant.vehicle.omega[:] = [200.0] * 4
    c = passthrough_commands(plant.sensors(), params)
    assert max(c.torque_nm) <= 60_000.0 / 200.0 + 1e-9


def test_commands_and_params_validate():
    with pytest.raises(ValueError, match="4 values"):
        ActuatorCommands(steer_rad=(0.0, 0.0), torque_nm=(0.0,) * 4)
    with pytest.raises(ValueError, match="non-finite"):
        ActuatorCommands(steer_rad=(math.nan, 0, 0, 0), torque_nm=(0.0,) * 4)
    with pytest.raises(ValueError, match="mass_kg"):
        VehicleParams(mass_kg=-1.0)
    with pytest.raises(ValueError, match="curvature_e_lateral"):
        TyreParams(curvature_e_lateral=1.5)
    with pytest.raises(ValueError, match="beta_sigma_rad"):
        SensorParams(beta_sigma_rad=-0.1)
    with pytest.raises(ValueError, match="dt_s"):
        PlantParams(dt_s=0.01)
    with pytest.raises(ValueError, match="mu"):
        Plant(scenario=straight_scenario(20.0)).reset(mu=2.0)


def test_time_is_step_count():
    plant = Plant(scenario=straight_scenario(10.0))
    plant.reset(entry_speed_mps=10.0, noise=False)
    for _ in range(1234):
        plant.step(ActuatorCommands())
    assert plant.t_ns == 1_234_000_000


def test_peak_a_y_is_the_largest_true_a_y_of_the_run_and_starts_again_each_run():
    """The run line's peak |a_y|: the largest |a_y| of the true state at the end of each control period (the rows
    simulate logs), not of the noisy sensor; a reset starts the next run from nothing."""
    sc = get_scenario("hdlc")
    result = simulate(sc, entry_speed_mps=80 / 3.6, noise=True, seed=3)
    true_peak = float(np.max(np.abs(result.log.a_y_mps2)))
    assert result.status.max_abs_a_y_mps2 == true_peak
    assert 0.3 * 9.81 < true_peak <= 0.85 * 9.81   # a double lane change, within the road's grip
    assert true_peak != float(np.max(np.abs(result.log.sensor_a_y_mps2)))

    plant = Plant(PlantParams(), sc, seed=3)
    plant.reset(entry_speed_mps=80 / 3.6, noise=False)
    seen = 0.0
    for _ in range(300):   # control periods: 3 s, well into the lane change
        commands = passthrough_commands(plant.sensors(), plant.params)
        for _ in range(10):
            plant.step(commands)
        seen = max(seen, abs(plant.vehicle.a_y))
    assert plant.course_status().max_abs_a_y_mps2 == seen > 0.3 * 9.81
    plant.reset(entry_speed_mps=80 / 3.6, noise=False)
    assert plant.course_status().max_abs_a_y_mps2 == 0.0
    for _ in range(10):
        plant.step(ActuatorCommands())
    assert plant.course_status().max_abs_a_y_mps2 == abs(plant.vehicle.a_y) < seen
