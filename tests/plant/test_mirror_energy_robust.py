"""Left/right mirror symmetry, energy dissipation when coasting and braking, low-speed robustness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_svc.core import Plant, get_scenario, simulate

from .conftest import cmd, run_open_loop, straight_scenario


@pytest.mark.parametrize("name", ["hdlc", "sine_dwell"])
def test_mirrored_manoeuvre_gives_mirrored_trajectory(name):
    sc = get_scenario(name)
    speed = 60 / 3.6 if name == "hdlc" else None
    a = simulate(sc, entry_speed_mps=speed).log
    b = simulate(sc.mirrored(), entry_speed_mps=speed).log
    assert len(a.t_s) == len(b.t_s)
    assert np.max(np.abs(a.y_m)) > 1.0  # the manoeuvre actually moves sideways
    np.testing.assert_allclose(b.x_m, a.x_m, atol=1e-6)
    np.testing.assert_allclose(b.y_m, -a.y_m, atol=1e-6)
    np.testing.assert_allclose(b.psi_rad, -a.psi_rad, atol=1e-8)
    np.testing.assert_allclose(b.yaw_rate_radps, -a.yaw_rate_radps, atol=1e-8)
    np.testing.assert_allclose(b.roll_rad, -a.roll_rad, atol=1e-8)
    np.testing.assert_allclose(b.delta_sw_rad, -a.delta_sw_rad, atol=1e-8)
    np.testing.assert_allclose(b.wheel_speed_radps[:, [1, 0, 3, 2]], a.wheel_speed_radps, atol=1e-8)


def _coast(torque_nm, seconds=6.0):
    v0 = 100 / 3.6
    plant = Plant(scenario=straight_scenario(v0))
    plant.reset(entry_speed_mps=v0, noise=False)
    energies = [plant.kinetic_energy_j()]
    for _ in range(int(seconds / 0.001)):
        plant.step(cmd(torque=(torque_nm,) * 4))
        energies.append(plant.kinetic_energy_j())
    return np.array(energies), plant


def test_coasting_never_gains_energy():
    e, plant = _coast(0.0)
    assert np.all(np.diff(e) <= 1e-9 * e[0])
    v = plant.state.v_x_mps
    # Independent estimate of the coast-down: drag + rolling resistance, ±15 %.
    m, cda, rho, fr = 1830.0, 0.62, 1.225, 0.010
    t, vv = 0.0, 100 / 3.6
    while t < 6.0:
        vv -= 0.001 * (0.5 * rho * cda * vv * vv + fr * m * 9.81) / (m + 4 * 1.5 / 0.33**2)
        t += 0.001
    assert (100 / 3.6 - v) == pytest.approx(100 / 3.6 - vv, rel=0.15)


def test_braking_loses_energy_faster_than_coasting():
    e_coast, _ = _coast(0.0, 2.0)
    e_brake, plant = _coast(-600.0, 2.0)
    assert np.all(np.diff(e_brake) <= 1e-9 * e_brake[0])
    assert e_brake[-1] < e_coast[-1] - 0.1 * (e_coast[0] - e_coast[-1])
    decel = -plant.state.a_x_mps2
    assert decel == pytest.approx(4 * 600.0 / 0.33 / 1830.0, rel=0.15)  # T/R per wheel, minus wheel inertia


@pytest.mark.parametrize("mu", [0.2, 0.85])
def test_hard_braking_through_standstill_stays_finite(mu):
    """Full negative torque from 3 m/s: on ice the wheels lock; the car stops; nothing blows up."""
    plant = Plant(scenario=straight_scenario(3.0, mu=mu))
    plant.reset(entry_speed_mps=3.0, noise=False)
    min_kappa = 0.0
    for k in range(3000):
        plant.step(cmd(steer=(0.1, 0.1, 0.0, 0.0), torque=(-1000.0,) * 4))
        st = plant.state
        if k < 600:
            min_kappa = min(min_kappa, min(st.slip_ratio))
        values = [st.x_m, st.y_m, st.v_x_mps, st.v_y_mps, st.yaw_rate_radps, *st.wheel_speed_radps]
        assert all(math.isfinite(x) for x in values)
        assert all(abs(w) <= 240.0 for w in st.wheel_speed_radps)  # motor max speed
        assert abs(st.v_x_mps) < 30.0 and abs(st.yaw_rate_radps) < 5.0
    if mu < 0.5:
        assert min_kappa < -0.5  # the wheels really locked / spun backwards


def test_standstill_is_quiet():
    plant = Plant(scenario=straight_scenario(1.0))
    plant.reset(entry_speed_mps=0.0, noise=False)
    run_open_loop(plant, 3.0, lambda p: cmd(steer=(0.3, 0.3, -0.05, -0.05)))
    st = plant.state
    assert abs(st.v_x_mps) < 1e-9 and abs(st.v_y_mps) < 1e-9 and abs(st.yaw_rate_radps) < 1e-9
    assert all(abs(w) < 1e-9 for w in st.wheel_speed_radps)
    s = plant.sensors()
    assert math.isfinite(s.beta_rad)
