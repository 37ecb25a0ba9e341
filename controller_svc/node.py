"""The controller side of the loop at the frame level: the pure controller, the CAN contract, no bus I/O.

The plant ends each cycle with PLANT_STATUS. When it arrives, `on_frame` checks that the cycle's other six
frames arrived since the previous PLANT_STATUS, each E2E-valid; then it commits any staged calibration at
this cycle boundary, steps the controller and returns the four answer frames (CTRL_STATUS last, echoing the
cycle). If a frame was missing or bad, the cycle runs with `inputs_valid=False` on the values held from the
last good frames (the controller bridges two such cycles, then degrades: CONTROL.md). If no PLANT_STATUS
comes at all, the real-time service calls `on_deadline`, which runs a cycle on held inputs flagged
INPUT_TIMEOUT. A deadline can fire while a late plant cycle is arriving: `deadline_frames` then says how many
of its frames the cycle ran on, which the real-time service reports (`deadline_event_message`) so that a replay
of a recording can run that cycle where the controller did (the bus order of the recording does not show it).

The controller's time is the plant's: t = cycle·10 ms, from the unwrapped 16-bit cycle counter, so lockstep
and in-process runs are deterministic. The compute time is measured with the injected `perf_ns` clock and
reported in CTRL_COORD, which the plant ignores.
"""

from __future__ import annotations

import math
import operator
import re
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from controller_svc.core.controller import Controller
from controller_svc.core.strategies import strategy_class
from controller_svc.core.types import ControllerCommands, ControllerInputs, ControllerTelemetry, Quad
from controller_svc.params.store import CommitResult, ParameterStore
from hil.core.codec import Codec, RxMonitor, RxStatus
from hil.core.signals import STEER_ACTUAL, STEER_CMD, TORQUE_ACTUAL, TORQUE_CMD, WHEEL_SPEED
from hil.core.types import CtrlMode, FaultFlags, SteerModeRequest

PLANT_MESSAGES = ("VEH_MOTION_1", "VEH_MOTION_2", "DRIVER_INPUT", "WHEEL_SPEEDS", "STEER_FB", "TORQUE_FB",
                  "PLANT_STATUS")
CYCLE_NS = 10_000_000
COMPUTE_BUDGET_US = 5000.0  # real time: half the cycle; a step taking longer is flagged DEADLINE_OVERRUN
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
_MODES = SteerModeRequest._value2member_map_
_HELD = int(FaultFlags.INPUTS_HELD)


def inputs_from_messages(values: dict[str, dict[str, float]]) -> ControllerInputs:
    """Decoded DBC values (degrees for angles) to the controller's SI inputs."""
    m1, m2, drv = values["VEH_MOTION_1"], values["VEH_MOTION_2"], values["DRIVER_INPUT"]
    ws, sf, tf = values["WHEEL_SPEEDS"], values["STEER_FB"], values["TORQUE_FB"]
    mode = int(drv["SteerModeReq"])
    return ControllerInputs(
        v_x_mps=m1["VehSpeed"], a_x_mps2=m1["LongAccel"], a_y_mps2=m1["LatAccel"],
        yaw_rate_radps=m2["YawRate"] * _RAD, beta_rad=m2["Sideslip"] * _RAD,
        delta_sw_rad=drv["SteerWheelAngle"] * _RAD, delta_sw_rate_radps=drv["SteerWheelRate"] * _RAD,
        a_x_req_mps2=drv["AccelReq"],
        steer_mode_req=SteerModeRequest(mode) if mode in _MODES else SteerModeRequest.AUTO,
        wheel_speed_radps=tuple(ws[k] for k in WHEEL_SPEED), mu_est=m2["RoadMuEst"],
        steer_actual_rad=tuple(sf[k] * _RAD for k in STEER_ACTUAL),
        torque_actual_nm=tuple(tf[k] for k in TORQUE_ACTUAL),
    )


_NEUTRAL = {
    "VEH_MOTION_1": {"VehSpeed": 0.0, "LongAccel": 0.0, "LatAccel": 0.0},
    "VEH_MOTION_2": {"YawRate": 0.0, "Sideslip": 0.0, "RoadMuEst": 0.85},
    "DRIVER_INPUT": {"SteerWheelAngle": 0.0, "SteerWheelRate": 0.0, "AccelReq": 0.0, "SteerModeReq": 0.0},
    "WHEEL_SPEEDS": dict.fromkeys(WHEEL_SPEED, 0.0),
    "STEER_FB": dict.fromkeys(STEER_ACTUAL, 0.0),
    "TORQUE_FB": dict.fromkeys(TORQUE_ACTUAL, 0.0),
}


class CycleRequest(NamedTuple):
    """A cycle the receive side decided to run: on these inputs, valid or not, with these input flags."""

    cycle: int
    valid: bool
    flags: FaultFlags
    inputs: ControllerInputs


class CycleRecord(NamedTuple):
    """What one cycle did (a NamedTuple: made every cycle, it costs a fifth of a frozen dataclass)."""

    cycle: int
    inputs_valid: bool
    commands: ControllerCommands
    telemetry: ControllerTelemetry
    flags: FaultFlags
    compute_us: float
    param_version: int
    inputs: ControllerInputs | None = None  # the decoded inputs of this cycle (XCP measurement: errors, states)


RECORD_FIELDS = ("omega_r_ref_radps", "beta_ref_rad", "omega_rd_radps", "omega_r_max_radps", "eta_4wd", "eta_fws",
                 "eta_rws", "eta1", "eta2", "sliding_s", "delta_mz_nm", "delta_f_driver_rad")

_RECORD_GETTER = operator.attrgetter(*RECORD_FIELDS)


class CycleLog:
    """Per-cycle record of the controller's reference and coordination telemetry, as numpy columns."""

    COLUMNS = ("cycle", *RECORD_FIELDS, "mode", "fault_flags", "param_version")

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, record: CycleRecord) -> None:
        tel = record.telemetry
        self.rows.append((float(record.cycle), *map(float, _RECORD_GETTER(tel)),
                          float(int(tel.mode)), float(int(record.flags)), float(record.param_version)))

    def arrays(self) -> dict:
        table = np.asarray(self.rows, dtype=float).reshape(len(self.rows), len(self.COLUMNS))
        return {n: table[:, i] for i, n in enumerate(self.COLUMNS)}


class ControllerNode:
    def __init__(self, controller: Controller, codec: Codec, store: ParameterStore | None = None, *,
                 perf_ns: Callable[[], int] = time.perf_counter_ns,
                 on_commit: Callable[[CommitResult, int], None] | None = None,
                 compute_budget_us: float | None = None):
        """``compute_budget_us``: flag DEADLINE_OVERRUN on a step that took longer (real time only: the flag
        depends on the wall clock, so lockstep and in-process runs leave it None and stay deterministic)."""
        self.controller = controller
        self.codec = codec
        self.store = store
        self.perf_ns = perf_ns
        self.on_commit = on_commit
        self.compute_budget_us = compute_budget_us
        self.rx = RxMonitor(codec, PLANT_MESSAGES)
        self._order = [s.name for s in codec.sent_by("CONTROLLER")]
        if self._order[-1] != "CTRL_STATUS":
            raise ValueError("CTRL_STATUS must be the controller's last frame")
        self._fresh: set[str] = set()
        self._bad = False
        self._taken = 0          # plant frames taken in since the last cycle ran
        self.deadline_frames = 0  # of the last cycle, if a deadline cycle: the plant frames it had of its cycle
        self._cycle: int | None = None   # unwrapped plant cycle of the last answered cycle
        self.last: CycleRecord | None = None
        self.cycles = 0
        self.degraded_cycles = 0
        self.held_cycles = 0
        self.overruns = 0
        self._pending_strategy: str | None = None

    @property
    def param_version(self) -> int:
        return self.store.version if self.store is not None else 0

    def request_strategy(self, name: str) -> None:
        """Switch strategy at the next cycle boundary (thread-safe enough: one attribute store)."""
        strategy_class(name)  # raises for an unknown name now, not in the hot loop
        self._pending_strategy = name

    def _unwrap(self, counter: int) -> int:
        if self._cycle is None:
            return counter
        base = self._cycle + 1
        return base + ((counter - base) % 65536 if (counter - base) % 65536 < 32768 else
                       (counter - base) % 65536 - 65536)

    def on_frame(self, frame_id: int, data: bytes, t_ns: int) -> list[tuple[int, bytes]] | None:
        request = self.intake_frame(frame_id, data, t_ns)
        return None if request is None else self.answer_frames(*answer_of(self.compute(request)))

    def on_deadline(self, t_ns: int) -> list[tuple[int, bytes]]:
        """No plant cycle arrived in time: run a degraded cycle on held values, flagged INPUT_TIMEOUT."""
        return self.answer_frames(*answer_of(self.compute(self.intake_deadline(t_ns))))

    # The three halves of a cycle, which `on_frame` and `on_deadline` chain: the receive side decides that a
    # cycle runs and on what (`intake_*`), the controller computes it (`compute`), the transmit side encodes
    # the answer (`answer_frames`). Only `compute` touches the controller and the parameter store, and what
    # passes between the halves is plain data, so the regression replay can run `compute` in a second process.

    def intake_frame(self, frame_id: int, data: bytes, t_ns: int) -> CycleRequest | None:
        """Feed one received frame; the cycle to run when it was the cycle's PLANT_STATUS, else None."""
        result = self.rx.feed(frame_id, data, t_ns)
        if result.status is RxStatus.UNKNOWN_ID:
            return None
        self._taken += 1
        if result.status is not RxStatus.OK:
            self._bad = True
            return None
        if result.name != "PLANT_STATUS":
            self._fresh.add(result.name)
            return None
        cycle = self._unwrap(int(result.values["CycleCounter"]))
        complete = self._fresh >= set(PLANT_MESSAGES[:-1])
        flags = FaultFlags.NONE
        if self._bad:
            flags |= FaultFlags.INPUT_E2E_INVALID
        if not complete:
            flags |= FaultFlags.INPUT_TIMEOUT
        self._fresh.clear()
        self._bad = False
        self.deadline_frames = 0
        return self._request(cycle, valid=complete and not flags, flags=flags)

    def intake_deadline(self, t_ns: int) -> CycleRequest:
        """The cycle to run when no plant cycle arrived in time: on held values, flagged INPUT_TIMEOUT.

        Polling the monitor at `t_ns` lets inputs silent for 10 periods time out, so the first frames after
        the stream returns resynchronise their alive counters instead of counting as jumps."""
        self.rx.poll(t_ns)
        cycle = (self._cycle + 1) if self._cycle is not None else 0
        flags = FaultFlags.INPUT_TIMEOUT | (FaultFlags.INPUT_E2E_INVALID if self._bad else FaultFlags.NONE)
        self.deadline_frames = self._taken
        self._fresh.clear()
        self._bad = False
        return self._request(cycle, valid=False, flags=flags)

    def _request(self, cycle: int, *, valid: bool, flags: FaultFlags) -> CycleRequest:
        held = {name: self.rx.values(name) or _NEUTRAL[name] for name in PLANT_MESSAGES[:-1]}
        self._cycle = cycle
        self._taken = 0
        return CycleRequest(cycle, valid, flags, inputs_from_messages(held))

    def compute(self, request: CycleRequest) -> CycleRecord:
        """Run one cycle: a pending strategy switch, the staged calibration, then the controller's step."""
        cycle, valid, flags, inputs = request
        if self._pending_strategy is not None:
            self.controller.set_strategy(self._pending_strategy)
            self._pending_strategy = None
        if self.store is not None:
            commit = self.store.commit()
            if commit.applied:
                self.controller.set_params(self.store.snapshot())
            elif commit.error:
                flags |= FaultFlags.PARAM_COMMIT_REFUSED
            if self.on_commit is not None:
                self.on_commit(commit, cycle)
        t0 = self.perf_ns()
        commands, telemetry = self.controller.step(inputs, cycle * CYCLE_NS, valid)
        compute_us = (self.perf_ns() - t0) / 1000.0
        flags = (flags | telemetry.fault_flags) if flags else telemetry.fault_flags  # IntFlag's | costs ~1 us
        if self.compute_budget_us is not None and compute_us > self.compute_budget_us:
            flags |= FaultFlags.DEADLINE_OVERRUN
            self.overruns += 1
        self.cycles += 1
        self.degraded_cycles += telemetry.mode is CtrlMode.DEGRADED
        self.held_cycles += bool(int(telemetry.fault_flags) & _HELD)  # on ints: IntFlag's operators cost more
        self.last = CycleRecord(cycle, valid, commands, telemetry, flags, compute_us, self.param_version, inputs)
        return self.last

    def answer_frames(self, cycle: int, steer_rad: Quad, torque_nm: Quad, eta: tuple[float, float, float],
                      strategy: int, mode: int, flags: int, compute_us: float, version: int
                      ) -> list[tuple[int, bytes]]:
        """The cycle's four answer frames, CTRL_STATUS last (``answer_of`` gives the arguments of a record)."""
        deg = _DEG
        messages = {
            "STEER_CMD": {k: v * deg for k, v in zip(STEER_CMD, steer_rad, strict=True)},
            "TORQUE_CMD": dict(zip(TORQUE_CMD, torque_nm, strict=True)),
            "CTRL_COORD": {"Eta4WD": eta[0], "EtaFWS": eta[1], "EtaRWS": eta[2],
                           "ComputeTime": float(min(round(compute_us), 4095))},
            "CTRL_STATUS": {"Strategy": float(strategy), "CtrlMode": float(mode), "FaultFlags": float(flags & 0xFF),
                            "ParamVersion": float(version), "CycleEcho": float(cycle % 65536)},
        }
        frames = []
        for name in self._order:
            # The core clips to the actuator limits; this catches a degree rounding a hair past them.
            frame_id, data, _ = self.codec.encode_saturated(name, messages[name])
            frames.append((frame_id, data))
        return frames


DEADLINE_EVENT = "deadline_mid_cycle"  # the event code of a deadline cycle that had part of a plant cycle
_DEADLINE_MESSAGE = re.compile(r"cycle (\d+) ran at its deadline on (\d+) plant frame")


def deadline_event_message(cycle: int, frames: int) -> str:
    """The event text of a deadline cycle that ran on ``frames`` plant frames of its cycle (the rest held)."""
    return (f"cycle {cycle} ran at its deadline on {frames} plant frame(s) of its cycle, the rest held "
            f"(the plant was late)")


def parse_deadline_event(message: str) -> tuple[int, int] | None:
    """(cycle, frames) of a ``deadline_event_message``, None for any other text."""
    m = _DEADLINE_MESSAGE.match(message)
    return (int(m[1]), int(m[2])) if m else None


def answer_of(record: CycleRecord) -> tuple:
    """What the transmit side encodes of a cycle (`ControllerNode.answer_frames`' arguments), as plain data."""
    tel = record.telemetry
    return (record.cycle, record.commands.steer_rad, record.commands.torque_nm,
            (tel.eta_4wd, tel.eta_fws, tel.eta_rws), int(tel.strategy), int(tel.mode), int(record.flags),
            record.compute_us, record.param_version)
