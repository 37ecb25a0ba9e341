"""The CAN contract between plant and controller: one DBC, shipped as package data."""

from pathlib import Path

VEHICLE_DBC = Path(__file__).with_name("vehicle.dbc")
