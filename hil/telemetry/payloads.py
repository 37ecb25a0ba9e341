"""Typed telemetry payloads: one ``msgspec.Struct`` per topic, encoded as MessagePack arrays.

Units are SI and in the field names (rad, rad/s, m/s, m/s^2, N*m, us = microseconds). Length-4 tuples
are indexed by ``hil.core.types.Wheel`` (FL, FR, RL, RR). Axes ISO 8855. Every payload starts with
``timestamp_ns``: the publisher's ``time.monotonic_ns()`` when it built the payload, used to measure
telemetry latency on the same machine (monotonic clocks are per boot, so it is meaningless across
machines). ``t_ns`` where present is the stack's own clock (virtual in lockstep mode).

Structs are ``array_like`` (fields travel by position, names stay out of the wire: a plant state is
~400 bytes instead of ~1 kB) and frozen, so a payload can be handed to the publisher thread safely. New
fields are appended at the end with a default, never inserted. ``decode`` checks every field's type
and enum range and raises ``PayloadError`` naming the topic and the offending field.
"""

from __future__ import annotations

import dataclasses
from enum import IntEnum
from typing import Any, TypeVar

import msgspec

from hil.core.types import CtrlMode, Manoeuvre, PlantMode, Strategy

Quad = tuple[float, float, float, float]
Hist = tuple[int, ...]  # counts per bin of hil.timing.HIST_EDGES_US
ParamValue = float | int

ZERO4: Quad = (0.0, 0.0, 0.0, 0.0)


class PayloadError(ValueError):
    """A payload could not be decoded into its topic's type (malformed bytes, wrong field type or range)."""


class _Payload(msgspec.Struct, array_like=True, frozen=True, forbid_unknown_fields=True):
    timestamp_ns: int


class PlantState(_Payload):
    """``hil/plant/state``, 100 Hz: vehicle, driver and course progress, one record per plant cycle."""

    cycle: int
    t_ns: int
    x_m: float
    y_m: float
    psi_rad: float
    v_x_mps: float
    v_y_mps: float
    yaw_rate_radps: float
    beta_rad: float
    a_x_mps2: float
    a_y_mps2: float
    roll_rad: float
    steer_actual_rad: Quad
    wheel_speed_radps: Quad
    torque_actual_nm: Quad
    delta_sw_rad: float
    delta_sw_rate_radps: float
    a_x_req_mps2: float
    preview_x_m: float
    preview_y_m: float
    cone_strikes: int
    progress: float
    manoeuvre: Manoeuvre
    plant_mode: PlantMode
    flags: int  # PLANT_STATUS.PlantFlags bits (hil.core.types.PlantFlags)
    mu: float = 0.0
    scenario: str = ""


class ControllerState(_Payload):
    """``hil/controller/state``, 100 Hz: the controller's status, commands and every
    ``controller_svc.core.types.ControllerTelemetry`` field under the same name."""

    cycle: int
    t_ns: int
    strategy: Strategy
    mode: CtrlMode
    fault_flags: int
    param_version: int
    compute_time_us: float
    steer_cmd_rad: Quad
    torque_cmd_nm: Quad
    steering_ratio: float = 0.0
    delta_f_driver_rad: float = 0.0
    delta_f_s_rad: float = 0.0
    delta_r_s_rad: float = 0.0
    delta_f_dc_rad: float = 0.0
    delta_r_dc_rad: float = 0.0
    delta_oc_rad: float = 0.0
    eta1: float = 0.0
    eta2: float = 0.0
    oblique_state: int = 0
    omega_rd_radps: float = 0.0
    omega_r_max_radps: float = 0.0
    delta_f_max_rad: float = 0.0
    beta_ref_rad: float = 0.0
    omega_r_ref_radps: float = 0.0
    sliding_s: float = 0.0
    delta_mz_nm: float = 0.0
    eta_4wd: float = 0.0
    eta_fws: float = 0.0
    eta_rws: float = 0.0
    delta_fws_rad: float = 0.0
    delta_rws_rad: float = 0.0
    delta_mz_4wd_nm: float = 0.0
    yaw_accel_est_radps2: float = 0.0
    lateral_force_est_n: Quad = ZERO4
    vertical_load_n: Quad = ZERO4
    slip_ratio: Quad = ZERO4
    alpha1_rad: float = 0.0
    alpha2_rad: float = 0.0
    force_x_req_n: float = 0.0
    qp_status: int = 0
    qp_iterations: int = 0
    allocation_fallback: bool = False
    yaw_moment_allocated_nm: float = 0.0
    mpc_status: int = 0
    mpc_iterations: int = 0
    inputs_nonfinite: bool = False
    output_clipped: bool = False
    output_replaced: bool = False
    input_age_cycles: int = 0
    mpc_fallback: bool = False
    allocation_fallback_count: int = 0
    mpc_fallback_count: int = 0


# Fields of ControllerState that ControllerTelemetry does not carry (the service edge fills them).
CONTROLLER_EDGE_FIELDS = ("timestamp_ns", "cycle", "param_version", "compute_time_us", "steer_cmd_rad",
                          "torque_cmd_nm")


def controller_state_from(
    telemetry: Any,
    *,
    timestamp_ns: int,
    cycle: int,
    param_version: int,
    compute_time_us: float,
    steer_cmd_rad: Quad,
    torque_cmd_nm: Quad,
) -> ControllerState:
    """Build the topic payload from a ``ControllerTelemetry`` record plus the service edge's fields."""
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(telemetry):
        v = getattr(telemetry, f.name)
        if isinstance(v, tuple):
            v = tuple(float(x) for x in v)
        elif isinstance(v, bool):
            pass
        elif f.name == "fault_flags":
            v = int(v)
        kwargs[f.name] = v
    return ControllerState(
        timestamp_ns=timestamp_ns, cycle=cycle, param_version=param_version, compute_time_us=compute_time_us,
        steer_cmd_rad=tuple(float(x) for x in steer_cmd_rad), torque_cmd_nm=tuple(float(x) for x in torque_cmd_nm),
        **kwargs,
    )


class Health(_Payload):
    """``hil/<service>/health``, 1 Hz: loop timing over the last window, bus and link counters.

    Counts are cumulative since the service started (a dashboard shows increases); rates and
    statistics cover the last ``window_s``. NaN means "not measured by this service".
    """

    service: str
    window_s: float
    cycle: int
    period_mean_us: float
    period_jitter_us: float
    period_max_us: float
    late_cycles: int
    overruns: int
    latency_us: float
    bus_load_pct: float
    frames_rx_per_s: float
    frames_tx_per_s: float
    e2e_errors: int
    timeouts: int
    telemetry_dropped: int = 0
    # Timing suite fields (NaN / 0 where a service does not measure them). Lateness: how long after its
    # deadline the loop woke, over the window; latency_p99_us: the window's p99 of latency_us's quantity.
    lateness_p50_us: float = float("nan")
    lateness_p99_us: float = float("nan")
    latency_p99_us: float = float("nan")
    deadline_cycles: int = 0   # controller: cycles its deadline timer ran (no plant cycle in time), cumulative
    held_cycles: int = 0       # controller: cycles bridged on held inputs (INPUTS_HELD), cumulative
    degraded_cycles: int = 0   # controller: DEGRADED cycles, cumulative
    # The window's lateness and latency as counts in the bins of hil.timing.HIST_EDGES_US (empty: not measured).
    lateness_hist: Hist = ()
    latency_hist: Hist = ()
    # The service's own CAN node, where its bus reports one (the local bus; "" and -1 elsewhere): its fault
    # confinement state ("active", "warning", "passive", "bus_off"), transmit and receive error counters, and,
    # cumulative, the frames its transmit queue refused (ENOBUFS, not sent) and the error frames it received.
    can_state: str = ""
    can_tec: int = -1
    can_rec: int = -1
    can_enobufs: int = 0
    can_error_frames: int = 0


class Severity(IntEnum):
    """Event severity; the numbers are Python ``logging`` levels."""

    DEBUG = 10
    INFO = 20
    WARNING = 30
    ERROR = 40
    CRITICAL = 50


class Event(_Payload):
    """``hil/<service>/events``: a human-readable event."""

    service: str
    severity: Severity
    code: str
    message: str


class RunAction(IntEnum):
    START = 0
    STOP = 1
    RESET = 2


class RunRequest(_Payload):
    """Query payload of ``hil/plant/run``. ``None`` fields keep the scenario's (or current) value."""

    action: RunAction
    manoeuvre: str = ""
    speed_mps: float | None = None
    mu: float | None = None
    strategy: Strategy | None = None
    mirrored: bool = False


class RunInfo(_Payload):
    """``hil/plant/run_info``: what a run was started with, once per run start (recordings and replay use it
    to run the same manoeuvre again). ``speed_mps``/``mu`` are the values in effect (never None)."""

    run_id: int
    manoeuvre: str
    speed_mps: float
    mu: float
    seed: int
    noise: bool
    mu_est_bias: float = 0.0
    mass_kg: float = 0.0  # 0: the plant's default vehicle


class StrategyRequest(_Payload):
    """Query payload of ``hil/controller/strategy``: switch the strategy at the next cycle boundary."""

    strategy: Strategy


class StrategyReply(_Payload):
    """Reply of ``hil/controller/strategy``: the strategy that will run from the next cycle."""

    accepted: bool
    reason: str
    strategy: Strategy


class RunReply(_Payload):
    """Reply of ``hil/plant/run``: accepted or refused, with the reason."""

    accepted: bool
    reason: str
    plant_mode: PlantMode
    run_id: int = 0


# --- calibration plane (hil/controller/calib/<op>) ---------------------------------------------------


class ParamInfo(msgspec.Struct, array_like=True, frozen=True, forbid_unknown_fields=True):
    index: int
    name: str
    block: str
    type: str
    unit: str
    default: ParamValue
    min: float
    max: float
    step: float
    description: str
    working: ParamValue
    reference: ParamValue


class CalibListRequest(_Payload):
    pass


class CalibListReply(_Payload):
    version: int
    params: list[ParamInfo]


class CalibGetRequest(_Payload):
    names: list[str] | None = None  # None: all parameters
    page: str = "working"


class CalibGetReply(_Payload):
    version: int
    page: str
    values: dict[str, ParamValue]


class CalibSetRequest(_Payload):
    values: dict[str, ParamValue]
    source: str = ""  # who asks (dashboard, cli, ...): the calibration log's source; "" = calibration_plane


class CalibSetReply(_Payload):
    """Sent after the cycle-boundary commit that applied the values."""

    version: int
    applied: dict[str, ParamValue]
    changed: list[str]


class PageAction(IntEnum):
    COPY_WORKING_TO_REFERENCE = 0
    COPY_REFERENCE_TO_WORKING = 1
    REVERT = 2  # names given: those; names None: all
    DIFF = 3


class CalibPageRequest(_Payload):
    action: PageAction
    names: list[str] | None = None
    source: str = ""


class CalibPageReply(_Payload):
    version: int
    diff: dict[str, tuple[ParamValue, ParamValue]]  # name -> (working, reference) after the action


class CalibFileRequest(_Payload):
    """``save`` / ``load`` of a parameter-set JSON file on the controller's host."""

    path: str
    page: str = "working"
    source: str = ""


class CalibFileReply(_Payload):
    version: int
    path: str
    count: int


class CalibChange(_Payload):
    """``hil/controller/calib/log``: one applied change of one parameter, from any path.

    ``cycle`` is the controller cycle whose step first used the new value (working page), or -1 for a
    reference-page change (it does not reach the control loop). ``op``: set, load, copy_reference_to_working,
    revert, copy_working_to_reference, startup; ``source``: who asked (dashboard, file, cli, xcp, ...)."""

    parameter: str
    old: ParamValue
    new: ParamValue
    page: str
    source: str
    version: int
    cycle: int
    op: str = ""


class CalibError(_Payload):
    """Error reply of any calibration op; the running values are unchanged."""

    op: str
    error: str


# --- recorder and replay (hil/recorder/*, hil/replay/*) ----------------------------------------------


class RecorderAction(IntEnum):
    START = 0   # open a new file (a no-op when recording)
    STOP = 1    # finish the file (footer, index)
    MARKER = 2  # a user marker with ``comment`` on /log
    STATUS = 3


class RecorderRequest(_Payload):
    action: RecorderAction
    comment: str = ""


class RecorderStatus(_Payload):
    """``hil/recorder/status``, 1 Hz and after every action: what the recorder is writing."""

    recording: bool
    path: str           # the current (or last) file
    size_bytes: int
    duration_s: float
    messages: int       # written to the current file
    dropped: int        # lost since the recorder started (queue full, disk error)
    error: str          # the last error ("" when none), e.g. a full disk
    files: int = 0      # files finished so far (rotation)
    markers: int = 0


class RecorderReply(_Payload):
    accepted: bool
    reason: str
    status: RecorderStatus


class ReplayAction(IntEnum):
    PAUSE = 0
    RESUME = 1
    SEEK = 2    # to ``position_s`` from the recording's start
    SPEED = 3   # replay at ``speed`` x real time
    STATUS = 4


class ReplayRequest(_Payload):
    action: ReplayAction
    position_s: float = 0.0
    speed: float = 1.0


class ReplayStatus(_Payload):
    """``hil/replay/status``, 5 Hz while a replay runs: a dashboard shows it as a timeline and marks what it
    displays as replayed."""

    path: str
    position_s: float
    duration_s: float
    speed: float
    paused: bool
    finished: bool
    messages: int


class ReplayReply(_Payload):
    accepted: bool
    reason: str
    status: ReplayStatus


T = TypeVar("T", bound=msgspec.Struct)

_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


def encode(payload: msgspec.Struct) -> bytes:
    return _ENCODER.encode(payload)


def decode(data: bytes | bytearray | memoryview, payload_type: type[T], *, topic: str = "") -> T:
    """Decode and validate; raise PayloadError with the topic and msgspec's field path on any problem."""
    dec = _DECODERS.get(payload_type)
    if dec is None:
        dec = _DECODERS[payload_type] = msgspec.msgpack.Decoder(payload_type)
    try:
        return dec.decode(data)
    except msgspec.DecodeError as exc:  # ValidationError is a DecodeError
        where = f" on {topic}" if topic else ""
        raise PayloadError(f"malformed {payload_type.__name__} payload{where} ({len(data)} bytes): {exc}") from None
