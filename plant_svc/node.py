"""The plant side of the loop at the frame level: the pure plant, the CAN contract, no I/O.

Each 10 ms cycle k:
1. `sensor_frames()` samples the sensors at t = k·10 ms and encodes the plant's seven frames, PLANT_STATUS
   last carrying cycle counter k;
2. `on_frame()` takes the controller's frames as they arrive, each tagged with the physics step (0..9 of
   the coming interval) at which it arrived; a command set becomes effective at the step after CTRL_STATUS
   (the controller's last frame) closes it, so commands apply "at the next physics step after receipt";
3. `advance()` runs the interval's ten 1 ms physics steps.

Commands are held for at most `command_timeout_cycles` (2) cycles without a fresh, E2E-valid set, each such
interval flagged COMMAND_HELD in the next PLANT_STATUS; on the next one the
plant goes safe (zero torque, rear steer 0, front steer straight from the driver through the driver's own
steering ratio) and flags it in PLANT_STATUS until commands return.

The real-time service computes arrival steps from receipt times; lockstep runs and the in-process runner
deliver the whole answer before the interval (step 0), which makes them deterministic and identical.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.core.codec import Codec, RxMonitor, RxStatus
from hil.core.signals import STEER_ACTUAL, STEER_CMD, TORQUE_ACTUAL, TORQUE_CMD, WHEEL_SPEED, WHEELS
from hil.core.types import PlantFlags, PlantMode
from plant_svc.core.plant import ActuatorCommands, Plant
from plant_svc.core.sensors import SensorSample

COMMAND_MESSAGES = ("STEER_CMD", "TORQUE_CMD", "CTRL_COORD", "CTRL_STATUS")
_DEG = 180.0 / math.pi


@dataclass(frozen=True, kw_only=True)
class PlantNodeConfig:
    command_timeout_cycles: int = 2   # hold 2, safe on the 3rd, as the controller degrades

    def __post_init__(self):
        if self.command_timeout_cycles < 0:
            raise ValueError("command_timeout_cycles must be >= 0")


def sensor_messages(sample: SensorSample) -> dict[str, dict[str, float]]:
    """The plant's sensor sample as DBC signal values (degrees for angles, as the contract says)."""
    return {
        "VEH_MOTION_1": {"VehSpeed": sample.v_x_mps, "LongAccel": sample.a_x_mps2, "LatAccel": sample.a_y_mps2},
        "VEH_MOTION_2": {"YawRate": sample.yaw_rate_radps * _DEG, "Sideslip": sample.beta_rad * _DEG,
                         "RoadMuEst": sample.mu_est},
        "DRIVER_INPUT": {"SteerWheelAngle": sample.delta_sw_rad * _DEG,
                         "SteerWheelRate": sample.delta_sw_rate_radps * _DEG,
                         "AccelReq": sample.a_x_req_mps2, "SteerModeReq": float(int(sample.steer_mode_req))},
        "WHEEL_SPEEDS": dict(zip(WHEEL_SPEED, sample.wheel_speed_radps, strict=True)),
        "STEER_FB": {k: v * _DEG for k, v in zip(STEER_ACTUAL, sample.steer_actual_rad, strict=True)},
        "TORQUE_FB": dict(zip(TORQUE_ACTUAL, sample.torque_actual_nm, strict=True)),
    }


class PlantNode:
    def __init__(self, plant: Plant, codec: Codec, config: PlantNodeConfig | None = None, *, record: bool = True):
        self.plant = plant
        self.codec = codec
        self.config = config or PlantNodeConfig()
        self.rx = RxMonitor(codec, COMMAND_MESSAGES)
        self._order = [s.name for s in codec.sent_by("PLANT")]
        if self._order[-1] != "PLANT_STATUS":
            raise ValueError("PLANT_STATUS must be the plant's last frame")
        self.record = record
        self.mode = PlantMode.IDLE
        self.cycle = 0
        self.last_sample: SensorSample | None = None
        self.last_echo: int | None = None
        self.saturated_clamps = 0
        self.cycle_late = False  # set by the real-time service: this cycle woke > 1 ms after its deadline
        # What the controller's CTRL_STATUS said during the current run, for the run's result line: each strategy
        # in the order first heard, and the first and last parameter version.
        self.run_strategies: tuple[int, ...] = ()
        self.run_param_versions: tuple[int, int] | None = None
        self._reset_command_state()
        self._rows: list[tuple] = []

    def _reset_command_state(self) -> None:
        self.command = ActuatorCommands()
        self._steer: tuple | None = None
        self._torque: tuple | None = None
        self._pending: list[tuple[int, ActuatorCommands]] = []
        self._carry: list[tuple[int, ActuatorCommands]] = []
        self._answered = False
        self.missed_cycles = 0
        self.safe = False
        self.command_held = False
        self._e2e_bad = False

    # ------------------------------------------------------------------------------------------ control
    def start(self, **reset_kwargs) -> None:
        """Reset the plant onto its scenario (Plant.reset keywords) and start cycle 0."""
        self.plant.reset(**reset_kwargs)
        self.cycle = 0
        self.mode = PlantMode.RUNNING
        self._reset_command_state()
        self._rows = []
        self.rx = RxMonitor(self.codec, COMMAND_MESSAGES)
        self.run_strategies, self.run_param_versions = (), None

    @property
    def finished(self) -> bool:
        return self.mode is PlantMode.FINISHED

    # ---------------------------------------------------------------------------------------- outbound
    def flags(self) -> PlantFlags:
        flags = PlantFlags.NONE
        if self.safe:
            flags |= PlantFlags.COMMAND_TIMEOUT
        if self.command_held:
            flags |= PlantFlags.COMMAND_HELD
        if self._e2e_bad:
            flags |= PlantFlags.COMMAND_E2E_INVALID
        if self.last_sample is not None and self.last_sample.saturated:
            flags |= PlantFlags.SENSOR_SATURATED
        struck, spun, off_course = self.plant.failure_flags()
        if struck:
            flags |= PlantFlags.CONE_STRIKE
        if spun:
            flags |= PlantFlags.SPIN
        if off_course:
            flags |= PlantFlags.OFF_COURSE
        if self.cycle_late:
            flags |= PlantFlags.CYCLE_LATE
        return flags

    def sensor_frames(self) -> list[tuple[int, bytes]]:
        """Sample the sensors now and encode the cycle's frames (PLANT_STATUS last)."""
        sample = self.plant.sensors()
        self.last_sample = sample
        messages = sensor_messages(sample)
        mode = PlantMode.SAFE if self.safe and self.mode is PlantMode.RUNNING else self.mode
        messages["PLANT_STATUS"] = {
            "PlantMode": float(int(mode)), "PlantFlags": float(int(self.flags())),
            "CycleCounter": float(self.cycle % 65536),
            "Manoeuvre": float(int(self.plant.scenario.manoeuvre)) if self.plant._scenario else 0.0,
            "SimTime": min(round(self.plant.t_s, 2), 10000.0),
        }
        frames = []
        for name in self._order:
            # Unit conversion and rounding can land a hair past a range the plant already clamped to.
            frame_id, data, saturated = self.codec.encode_saturated(name, messages[name])
            self.saturated_clamps += saturated
            frames.append((frame_id, data))
        if self.record:
            self._record(sample)
        return frames

    # ----------------------------------------------------------------------------------------- inbound
    def on_frame(self, frame_id: int, data: bytes, step: int = 0) -> None:
        """A controller frame; `step` is the first physics step of the coming interval that starts after
        its receipt (0 in lockstep, ceil(receipt offset / dt) in real time; >= 10 falls in a later one)."""
        result = self.rx.feed(frame_id, data, self.plant.t_ns)
        if result.status is RxStatus.UNKNOWN_ID:
            return
        if result.status is not RxStatus.OK:
            self._e2e_bad = True
            return
        v = result.values
        if result.name == "STEER_CMD":
            self._steer = tuple(v[k] / _DEG for k in STEER_CMD)
        elif result.name == "TORQUE_CMD":
            self._torque = tuple(v[k] for k in TORQUE_CMD)
        elif result.name == "CTRL_STATUS":
            self.last_echo = int(v["CycleEcho"])
            if self.mode is PlantMode.RUNNING:
                self._heard_status(int(v["Strategy"]), int(v["ParamVersion"]))
            if self._steer is not None and self._torque is not None:
                cmd = ActuatorCommands(steer_rad=self._steer, torque_nm=self._torque)
                effective = max(int(step), 0)
                if effective < self.plant.params.control_period_steps:
                    self._pending.append((effective, cmd))
                else:
                    self._carry.append((effective - self.plant.params.control_period_steps, cmd))
                self._answered = True
                self._e2e_bad = False
            self._steer = self._torque = None

    def _heard_status(self, strategy: int, version: int) -> None:
        if strategy not in self.run_strategies:
            self.run_strategies += (strategy,)
        first = version if self.run_param_versions is None else self.run_param_versions[0]
        self.run_param_versions = (first, version)

    # ---------------------------------------------------------------------------------------- physics
    def _safe_command(self) -> ActuatorCommands:
        p = self.plant.params
        lim = p.steering.limit_front_rad
        ratio = p.driver.ratio_at(self.plant.vehicle.v_x)
        delta_f = min(max(self.plant.driver.steer_wheel_rad / ratio, -lim), lim)
        return ActuatorCommands(steer_rad=(delta_f, delta_f, 0.0, 0.0), torque_nm=(0.0, 0.0, 0.0, 0.0))

    def advance(self) -> None:
        """Run the interval's physics steps, applying each command set from its effective step."""
        if self.mode is not PlantMode.RUNNING:
            raise RuntimeError(f"the plant is not running (mode {self.mode.name})")
        if self._answered:
            self.missed_cycles = 0
            self.safe = False
        else:
            self.missed_cycles += 1
            if self.missed_cycles > self.config.command_timeout_cycles:
                self.safe = True
        self.command_held = not self._answered and not self.safe
        pending = sorted(self._pending, key=lambda p: p[0])
        self._pending, self._carry = self._carry, []
        self._answered = bool(self._pending)
        n = self.plant.params.control_period_steps
        i = 0
        plant_step, safe = self.plant.step, self.safe
        for step in range(n):
            while i < len(pending) and pending[i][0] <= step:
                self.command = pending[i][1]
                i += 1
            plant_step(self._safe_command() if safe else self.command)
        self.cycle += 1
        if self.plant.completed or self.plant.t_s >= self.plant.duration_s - 1e-9:
            self.mode = PlantMode.FINISHED

    def idle(self) -> None:
        """A cycle with the plant parked (IDLE or FINISHED): the cycle counter runs on, physics does not."""
        self._pending.clear()
        self._carry.clear()
        self._answered = False
        self.cycle += 1

    def stop(self) -> None:
        self.mode = PlantMode.IDLE

    # -------------------------------------------------------------------------------------- recording
    def _record(self, sample: SensorSample) -> None:
        veh = self.plant.vehicle
        beta = 0.0 if abs(veh.v_x) + abs(veh.v_y) < 1e-6 else math.atan2(veh.v_y, abs(veh.v_x))
        self._rows.append((
            self.plant.t_s, veh.x, veh.y, veh.psi, veh.v_x, veh.v_y, veh.r, beta, veh.a_x, veh.a_y, veh.phi,
            self.plant.driver.steer_wheel_rad, self.plant.driver.steer_wheel_rate_radps,
            *self.plant.steering.angle_rad, *self.plant.motors.torque_nm, *self.command.steer_rad,
            *self.command.torque_nm, float(self.safe), float(self.command_held),
        ))

    LOG_COLUMNS = ("t_s", "x_m", "y_m", "psi_rad", "v_x_mps", "v_y_mps", "yaw_rate_radps", "beta_rad", "a_x_mps2",
                   "a_y_mps2", "roll_rad", "delta_sw_rad", "delta_sw_rate_radps",
                   *(f"steer_actual_{w}_rad" for w in WHEELS), *(f"torque_actual_{w}_nm" for w in WHEELS),
                   *(f"steer_cmd_{w}_rad" for w in WHEELS), *(f"torque_cmd_{w}_nm" for w in WHEELS), "safe",
                   "command_held")

    def log(self) -> dict[str, np.ndarray]:
        """The per-cycle trajectory recorded at each sensor sample (true state, not the noisy sensors)."""
        if not self._rows:
            return {c: np.zeros(0) for c in self.LOG_COLUMNS}
        table = np.asarray(self._rows, dtype=float)
        return {c: table[:, i] for i, c in enumerate(self.LOG_COLUMNS)}
