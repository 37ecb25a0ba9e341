"""Calibration parameter store of the controller (working and reference pages, atomic commits)."""

from controller_svc.core.config import ParameterError
from controller_svc.params.store import CommitResult, ParameterSpec, ParameterStore, parameter_specs

__all__ = ["CommitResult", "ParameterError", "ParameterSpec", "ParameterStore", "parameter_specs"]
