"""The XCP measurement area: the controller's internal signals of one cycle, one 4-byte slot each.

Read from what the controller already reports per cycle (``controller_svc.node.CycleRecord``: the telemetry
record, the commands, the fault flags, the compute time, the parameter version and the decoded inputs), so
DAQ and polling show exactly what the Zenoh telemetry and the controller log show for the same cycle. The
order is the address order and stable: new signals are appended at the end, never inserted.

Types: ``f32`` (FLOAT32_IEEE), ``u32`` (ULONG), ``i32`` (SLONG); little-endian like the rest of the map.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

_WHEELS = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True, kw_only=True, slots=True)
class SignalSpec:
    name: str           # "<group>.<field>", the A2L MEASUREMENT name
    group: str          # the controller block (A2L GROUP)
    type: str           # "f32", "u32" or "i32"
    unit: str
    lower: float        # A2L LowerLimit / UpperLimit (physical range a tool displays)
    upper: float
    description: str
    get: Callable[[Any], float | int]   # value of this signal in a CycleRecord


def _f(group: str, field: str, unit: str, lo: float, hi: float, desc: str, get: Callable) -> SignalSpec:
    return SignalSpec(name=f"{group}.{field}", group=group, type="f32", unit=unit, lower=lo, upper=hi,
                      description=desc, get=get)


def _u(group: str, field: str, unit: str, hi: float, desc: str, get: Callable) -> SignalSpec:
    return SignalSpec(name=f"{group}.{field}", group=group, type="u32", unit=unit, lower=0.0, upper=hi,
                      description=desc, get=get)


def _i(group: str, field: str, unit: str, lo: float, hi: float, desc: str, get: Callable) -> SignalSpec:
    return SignalSpec(name=f"{group}.{field}", group=group, type="i32", unit=unit, lower=lo, upper=hi,
                      description=desc, get=get)


def _tel(attr: str) -> Callable:
    return lambda r: getattr(r.telemetry, attr)


def _inp(attr: str) -> Callable:
    return lambda r: getattr(r.inputs, attr) if r.inputs is not None else math.nan


_PI = math.pi

SIGNALS: tuple[SignalSpec, ...] = (
    # references, eqs. (18), (19), (24)-(27)
    _f("references", "omega_r_ref_radps", "rad/s", -5, 5, "yaw-rate reference omega_r_ref", _tel("omega_r_ref_radps")),
    _f("references", "beta_ref_rad", "rad", -1, 1, "sideslip reference beta_ref", _tel("beta_ref_rad")),
    _f("references", "omega_rd_radps", "rad/s", -5, 5, "desired yaw rate omega_rd", _tel("omega_rd_radps")),
    _f("references", "omega_r_max_radps", "rad/s", 0, 5, "yaw-rate bound omega_r_max, eq. (18)",
       _tel("omega_r_max_radps")),
    _f("references", "delta_f_max_rad", "rad", 0, 1, "front steer bound", _tel("delta_f_max_rad")),
    # inputs and tracking errors
    _f("inputs", "v_x_mps", "m/s", -10, 80, "longitudinal speed (decoded input)", _inp("v_x_mps")),
    _f("inputs", "a_y_mps2", "m/s^2", -20, 20, "lateral acceleration (decoded input)", _inp("a_y_mps2")),
    _f("inputs", "yaw_rate_radps", "rad/s", -5, 5, "yaw rate (decoded input)", _inp("yaw_rate_radps")),
    _f("inputs", "beta_rad", "rad", -1, 1, "sideslip (decoded input)", _inp("beta_rad")),
    _f("inputs", "delta_sw_rad", "rad", -_PI * 4, _PI * 4, "steering-wheel angle (decoded input)",
       _inp("delta_sw_rad")),
    _f("errors", "yaw_rate_error_radps", "rad/s", -5, 5, "yaw rate minus its reference",
       lambda r: (r.inputs.yaw_rate_radps - r.telemetry.omega_r_ref_radps) if r.inputs is not None else math.nan),
    _f("errors", "beta_error_rad", "rad", -1, 1, "sideslip minus its reference",
       lambda r: (r.inputs.beta_rad - r.telemetry.beta_ref_rad) if r.inputs is not None else math.nan),
    # feedforward, eqs. (12)-(23)
    _f("feedforward", "steering_ratio", "-", 0, 40, "variable steering ratio, eqs. (8)-(11)",
       _tel("steering_ratio")),
    _f("feedforward", "delta_f_driver_rad", "rad", -1, 1, "driver front steer", _tel("delta_f_driver_rad")),
    _f("feedforward", "delta_f_s_rad", "rad", -1, 1, "feedforward front steer, steady state", _tel("delta_f_s_rad")),
    _f("feedforward", "delta_r_s_rad", "rad", -1, 1, "feedforward rear steer, steady state", _tel("delta_r_s_rad")),
    _f("feedforward", "delta_f_dc_rad", "rad", -1, 1, "feedforward front steer, dynamic", _tel("delta_f_dc_rad")),
    _f("feedforward", "delta_r_dc_rad", "rad", -1, 1, "feedforward rear steer, dynamic", _tel("delta_r_dc_rad")),
    _f("feedforward", "delta_oc_rad", "rad", -1, 1, "oblique-motion steer", _tel("delta_oc_rad")),
    _f("feedforward", "eta1", "-", 0, 1, "intention weight eta_1", _tel("eta1")),
    _f("feedforward", "eta2", "-", 0, 1, "intention weight eta_2", _tel("eta2")),
    _i("feedforward", "oblique_state", "-", -1, 10, "oblique-motion state", _tel("oblique_state")),
    # SMC, eqs. (28)-(33)
    _f("smc", "sliding_s", "-", -100, 100, "sliding surface s", _tel("sliding_s")),
    _f("smc", "delta_mz_nm", "N*m", -20000, 20000, "yaw-moment demand Delta M_z", _tel("delta_mz_nm")),
    # coordination, eqs. (41)-(53)
    _f("coordination", "eta_4wd", "-", 0, 1, "coordination weight eta_4WD", _tel("eta_4wd")),
    _f("coordination", "eta_fws", "-", 0, 1, "coordination weight eta_FWS", _tel("eta_fws")),
    _f("coordination", "eta_rws", "-", 0, 1, "coordination weight eta_RWS", _tel("eta_rws")),
    _f("coordination", "delta_fws_rad", "rad", -1, 1, "front steer correction", _tel("delta_fws_rad")),
    _f("coordination", "delta_rws_rad", "rad", -1, 1, "rear steer correction", _tel("delta_rws_rad")),
    _f("coordination", "delta_mz_4wd_nm", "N*m", -20000, 20000, "yaw moment by torque vectoring",
       _tel("delta_mz_4wd_nm")),
    _f("coordination", "yaw_accel_est_radps2", "rad/s^2", -50, 50, "yaw acceleration estimate",
       _tel("yaw_accel_est_radps2")),
    _f("coordination", "alpha1_rad", "rad", -1, 1, "front slip angle estimate", _tel("alpha1_rad")),
    _f("coordination", "alpha2_rad", "rad", -1, 1, "rear slip angle estimate", _tel("alpha2_rad")),
    # allocation, eqs. (54)-(59)
    _f("allocation", "force_x_req_n", "N", -50000, 50000, "longitudinal force demand", _tel("force_x_req_n")),
    _f("allocation", "yaw_moment_allocated_nm", "N*m", -20000, 20000, "yaw moment the allocation achieved",
       _tel("yaw_moment_allocated_nm")),
    _i("allocation", "qp_status", "-", -100, 100, "allocation QP status (DAQP exit flag: 1 optimal; -99 data not "
       "finite)", _tel("qp_status")),
    _u("allocation", "qp_iterations", "-", 100000, "allocation QP iterations (DAQP)", _tel("qp_iterations")),
    # commands sent this cycle
    *(_f("commands", f"steer_{w}_rad", "rad", -1, 1, f"steer command {w.upper()}",
         lambda r, i=i: r.commands.steer_rad[i]) for i, w in enumerate(_WHEELS)),
    *(_f("commands", f"torque_{w}_nm", "N*m", -1000, 1000, f"torque command {w.upper()}",
         lambda r, i=i: r.commands.torque_nm[i]) for i, w in enumerate(_WHEELS)),
    # status
    _u("status", "mode", "-", 10, "controller mode (CtrlMode)", lambda r: int(r.telemetry.mode)),
    _u("status", "strategy", "-", 10, "strategy (Strategy)", lambda r: int(r.telemetry.strategy)),
    _u("status", "fault_flags", "-", 255, "CTRL_STATUS fault flags", lambda r: int(r.flags)),
    _f("status", "compute_time_us", "us", 0, 100000, "controller step compute time", lambda r: r.compute_us),
    _u("status", "param_version", "-", 65535, "parameter version (CTRL_STATUS.ParamVersion)",
       lambda r: r.param_version),
    _u("status", "cycle", "-", 4294967295, "plant cycle answered", lambda r: r.cycle),
    _u("status", "input_age_cycles", "cycles", 1000, "cycles in a row on held inputs", _tel("input_age_cycles")),
)

SIGNAL_STRUCT_CODES = {"f32": "f", "u32": "I", "i32": "i"}


def record_values(record: Any, signals: tuple[SignalSpec, ...] = SIGNALS) -> list[float | int]:
    """The signals' values in a CycleRecord, in slot order (ints clamped into their 32-bit type)."""
    out: list[float | int] = []
    for s in signals:
        v = s.get(record)
        if s.type == "u32":
            v = min(max(int(v), 0), 0xFFFF_FFFF)
        elif s.type == "i32":
            v = min(max(int(v), -0x8000_0000), 0x7FFF_FFFF)
        else:
            v = float(v)
        out.append(v)
    return out
