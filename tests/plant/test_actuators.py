"""Actuators: step responses against eq. (60)/(61) via scipy, end stops, rate limit, envelope."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from plant_svc.core import MotorParams, SteeringActuatorParams
from plant_svc.core.actuators import InWheelMotors, SteeringActuators

DT = 0.001
T_END = 0.5


def rise_and_overshoot(t, y, final):
    y = np.asarray(y) / final
    t10 = t[np.argmax(y >= 0.1)]
    t90 = t[np.argmax(y >= 0.9)]
    return t90 - t10, max(y.max() - 1.0, 0.0)


def analytic(num, den):
    t = np.arange(0.0, T_END, DT / 10)
    _, y = signal.step(signal.TransferFunction(num, den), T=t)
    return rise_and_overshoot(t, y, 1.0)


def test_steering_step_matches_eq60():
    rise_ref, os_ref = analytic([2209.0], [1.0, 77.08, 2209.0])
    act = SteeringActuators(SteeringActuatorParams(), DT)
    step = math.radians(1.0)
    t = np.arange(1, int(T_END / DT) + 1) * DT
    y = []
    for _ in t:
        act.step((step, step, step, step))
        y.append(act.angle_rad[0])
    rise, os_ = rise_and_overshoot(np.concatenate([[0.0], t]), [0.0, *y], step)
    print(f"steer: rise {rise * 1e3:.1f} ms (analytic {rise_ref * 1e3:.1f}), overshoot {os_:.4f} ({os_ref:.4f})")
    assert rise == pytest.approx(rise_ref, rel=0.05, abs=DT)
    assert os_ == pytest.approx(os_ref, rel=0.05, abs=1e-4)
    assert act.angle_rad[2] == pytest.approx(step, rel=1e-3)


def test_motor_step_matches_eq61():
    rise_ref, os_ref = analytic([1.0], [1.25e-5, 0.005, 1.0])
    mot = InWheelMotors(MotorParams(), DT / 10)  # finer step to resolve a ~6 ms rise time
    t = np.arange(1, int(0.05 / (DT / 10)) + 1) * (DT / 10)
    y = []
    for _ in t:
        mot.step((100.0,) * 4, (10.0,) * 4)
        y.append(mot.torque_nm[0])
    rise, os_ = rise_and_overshoot(np.concatenate([[0.0], t]), [0.0, *y], 100.0)
    print(f"motor: rise {rise * 1e3:.2f} ms (analytic {rise_ref * 1e3:.2f}), overshoot {os_:.4f} ({os_ref:.4f})")
    assert rise == pytest.approx(rise_ref, rel=0.05)
    assert os_ == pytest.approx(os_ref, rel=0.05)


def test_motor_at_1ms_samples_the_continuous_response():
    """The ZOH discretisation is exact: 1 ms samples equal scipy's continuous step response."""
    mot = InWheelMotors(MotorParams(), DT)
    t = np.arange(0, 41) * DT
    _, y_ref = signal.step(signal.TransferFunction([1.0], [1.25e-5, 0.005, 1.0]), T=t)
    y = [0.0]
    for _ in t[1:]:
        mot.step((1.0,) * 4, (0.0,) * 4)
        y.append(mot.torque_nm[0])
    np.testing.assert_allclose(y, y_ref, atol=1e-9)


def test_large_steer_steps_clip_at_end_stops():
    p = SteeringActuatorParams()
    act = SteeringActuators(p, DT)
    peak = [0.0] * 4
    for _ in range(2000):
        act.step((math.radians(45.0), math.radians(-45.0), math.radians(20.0), math.radians(-20.0)))
        for i in range(4):
            peak[i] = max(peak[i], abs(act.angle_rad[i]))
    assert peak[0] <= p.limit_front_rad and peak[1] <= p.limit_front_rad
    assert peak[2] <= p.limit_rear_rad and peak[3] <= p.limit_rear_rad
    assert act.angle_rad[0] == pytest.approx(math.radians(30.0))
    assert act.angle_rad[3] == pytest.approx(math.radians(-6.0))


def test_overshoot_never_passes_the_stop():
    """A command exactly at the stop: the 2nd-order overshoot must not push the output beyond it."""
    p = SteeringActuatorParams()
    act = SteeringActuators(p, DT)
    lim = (p.limit_front_rad, p.limit_front_rad, p.limit_rear_rad, p.limit_rear_rad)
    for _ in range(1000):
        act.step(lim)
        assert all(abs(act.angle_rad[i]) <= lim[i] for i in range(4))


def test_rate_limit_holds_on_large_steps():
    p = SteeringActuatorParams()
    act = SteeringActuators(p, DT)
    prev = 0.0
    max_rate = 0.0
    for _ in range(1000):
        act.step((math.radians(25.0), 0.0, 0.0, 0.0))
        max_rate = max(max_rate, abs(act.angle_rad[0] - prev) / DT)
        prev = act.angle_rad[0]
    assert max_rate <= p.rate_limit_radps * (1 + 1e-9)
    assert max_rate == pytest.approx(p.rate_limit_radps, rel=1e-6)  # it is the active limit


@settings(max_examples=50, deadline=None)
@given(
    command=st.floats(min_value=-5000.0, max_value=5000.0),
    wheel_speed=st.floats(min_value=-240.0, max_value=240.0),
)
def test_torque_never_exceeds_envelope(command, wheel_speed):
    p = MotorParams()
    mot = InWheelMotors(p, DT)
    envelope = min(p.peak_torque_nm, p.peak_power_w / max(abs(wheel_speed), 1e-9))
    for _ in range(60):
        mot.step((command,) * 4, (wheel_speed,) * 4)
        assert abs(mot.torque_nm[0]) <= envelope * (1 + 1e-12)
        if abs(wheel_speed) >= p.max_speed_radps:  # no motoring torque at the maximum speed
            assert mot.torque_nm[0] * wheel_speed <= 1e-9


def test_envelope_drops_when_wheel_speeds_up():
    """Output at full torque is pulled down to P/ω as the wheel passes the base speed."""
    p = MotorParams()
    mot = InWheelMotors(p, DT)
    for _ in range(100):
        mot.step((1000.0,) * 4, (30.0,) * 4)
    assert mot.torque_nm[0] == pytest.approx(1000.0, rel=1e-3)
    mot.step((1000.0,) * 4, (200.0,) * 4)
    assert mot.torque_nm[0] <= p.peak_power_w / 200.0 + 1e-9
