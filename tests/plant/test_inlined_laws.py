"""The 1 ms loop inlines two laws for speed; they must stay the same laws, bit for bit: the vehicle's tyre
forces are MagicFormulaTyre.forces, the motors' command clamp is MotorParams.torque_bounds_nm."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from plant_svc.core import MotorParams, PlantParams
from plant_svc.core.actuators import InWheelMotors
from plant_svc.core.tyre import MagicFormulaTyre
from plant_svc.core.vehicle import VehicleDynamics

DT = 0.001


@settings(max_examples=60, deadline=None)
@given(
    speed=st.floats(min_value=0.0, max_value=45.0),
    steer=st.floats(min_value=-0.5, max_value=0.5),
    torque=st.floats(min_value=-1500.0, max_value=1500.0),
    mu=st.floats(min_value=0.0, max_value=1.2),
)
def test_vehicle_tyre_forces_are_the_tyre_law(speed, steer, torque, mu):
    # The tyre sees the damped slip α'_d (alpha_eff; = α' above the low-speed damping band).
    p = PlantParams()
    veh = VehicleDynamics(p.vehicle, p.tyre, DT)
    tyre = MagicFormulaTyre(p.tyre)
    scale = (p.tyre.cornering_scale_front,) * 2 + (p.tyre.cornering_scale_rear,) * 2
    veh.reset(speed)
    for k in range(40):
        veh.step((steer, steer, -0.1 * steer, -0.1 * steer), (torque, -torque * (k % 3), torque, 0.0), mu)
        for i in range(4):
            fx, fy, _ = tyre.forces(veh.fz[i], veh.kappa[i], veh.alpha_eff[i], mu, scale[i])
            assert (veh.fx[i], veh.fy[i]) == (fx, fy)


@settings(max_examples=200, deadline=None)
@given(
    command=st.floats(min_value=-5000.0, max_value=5000.0),
    wheel_speed=st.floats(min_value=-260.0, max_value=260.0),
)
def test_motor_clamp_is_the_envelope(command, wheel_speed):
    p = MotorParams()
    mot = InWheelMotors(p, DT)
    ref = InWheelMotors(p, DT)
    lo, hi = p.torque_bounds_nm(wheel_speed)
    u = min(max(command, lo), hi)
    for _ in range(30):
        mot.step((command,) * 4, (wheel_speed,) * 4)
        ref.step((u,) * 4, (wheel_speed,) * 4)  # a command inside the bounds passes unclamped
        assert mot.torque_nm == ref.torque_nm
        assert all(lo <= t <= hi for t in mot.torque_nm)
    assert math.isfinite(mot.torque_nm[0])
