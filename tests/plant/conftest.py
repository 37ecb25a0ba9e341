"""Shared helpers for the plant physics tests. Independent references live in the tests."""

from __future__ import annotations

import math

import pytest

from hil.core.types import Manoeuvre
from plant_svc.core import ActuatorCommands, Plant, PlantParams, Scenario
from plant_svc.core.manoeuvres import open_course

# Table 2 of the paper, restated here so the tests do not read the code under test.
M_KG = 1830.0
A_M = 1.4
B_M = 1.65
IZ = 3234.0
K_F = -127_800.0
K_R = -109_200.0
TRACK_M = 1.6
G = 9.81


def straight_scenario(speed_mps: float, mu: float = 0.85, duration_s: float = 30.0) -> Scenario:
    return Scenario(
        name="straight",
        manoeuvre=Manoeuvre.NONE,
        course=open_course(),
        entry_speed_mps=speed_mps,
        mu=mu,
        preview_s=0.5,
        duration_s=duration_s,
    )


def run_open_loop(plant: Plant, seconds: float, command_fn) -> None:
    """Apply command_fn(plant) -> ActuatorCommands, refreshed every 10 ms, for ``seconds``."""
    n_cycles = round(seconds / 0.01)
    for _ in range(n_cycles):
        cmd = command_fn(plant)
        for _ in range(10):
            plant.step(cmd)


def speed_hold_torque(plant: Plant, target_mps: float, gain_n_per_mps: float = 3000.0) -> float:
    """Per-wheel torque for a simple proportional speed hold plus road-load feed-forward."""
    p = plant.params
    v = plant.vehicle.v_x
    road = 0.5 * 1.225 * p.vehicle.drag_area_m2 * v * v + p.vehicle.rolling_resistance_coeff * M_KG * G
    force = road + gain_n_per_mps * (target_mps - v)
    return force * p.tyre.rolling_radius_m / 4.0


@pytest.fixture
def params() -> PlantParams:
    return PlantParams()


def cmd(steer=(0.0, 0.0, 0.0, 0.0), torque=(0.0, 0.0, 0.0, 0.0)) -> ActuatorCommands:
    return ActuatorCommands(steer_rad=tuple(steer), torque_nm=tuple(torque))


DEG = math.pi / 180.0
