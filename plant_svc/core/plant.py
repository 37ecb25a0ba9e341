"""The plant: vehicle + tyres + actuators + sensors + driver + course referee, one pure object.

Usage (what the service does, one physics step per 1 ms, one sample per 10 ms):

    plant = Plant(PlantParams(), get_scenario("hdlc"), seed=1)
    plant.reset(entry_speed_mps=25.0, mu=0.85, noise=True)
    sample = plant.sensors()                 # SensorSample, noise drawn now
    for _ in range(10):
        plant.step(ActuatorCommands(steer_rad=(...4), torque_nm=(...4)))

Inputs: ``ActuatorCommands`` (per-wheel road-wheel steer requests [rad] and motor torque requests
[N·m], hil.core.types.Wheel order), held by the caller between control periods.
Outputs: ``sensors()`` (noisy, clamped to the CAN ranges), ``driver_output()`` (noise-free driver
signals), ``state`` (the true vehicle state), ``course_status()`` (cone strikes, spin, completion).
Time is the step count: ``t_ns = steps·dt``; nothing here reads a clock. Same seed, same
parameters and same command sequence give bit-identical results.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hil.core.types import Wheel
from plant_svc.core.actuators import InWheelMotors, SteeringActuators
from plant_svc.core.driver import PreviewDriver
from plant_svc.core.manoeuvres import Scenario, footprint_hits
from plant_svc.core.params import GRAVITY_MPS2, PlantParams, check_mu
from plant_svc.core.sensors import (
    RANGE_ACCEL_MPS2,
    RANGE_ACCEL_REQ_MPS2,
    RANGE_BETA_RAD,
    RANGE_MU_EST,
    RANGE_STEER_FRONT_RAD,
    RANGE_STEER_REAR_RAD,
    RANGE_STEER_WHEEL_RAD,
    RANGE_STEER_WHEEL_RATE_RADPS,
    RANGE_TORQUE_NM,
    RANGE_V_X_MPS,
    RANGE_WHEEL_SPEED_RADPS,
    RANGE_YAW_RATE_RADPS,
    SensorSample,
    clamp,
)
from plant_svc.core.vehicle import VehicleDynamics, VehicleState

_WHEEL_NAMES = tuple(w.name for w in Wheel)
_WHEEL_SPEED_SIGNALS = tuple(f"wheel_speed_{n}" for n in _WHEEL_NAMES)
_STEER_SIGNALS = tuple(f"steer_{n}" for n in _WHEEL_NAMES)
_TORQUE_SIGNALS = tuple(f"torque_{n}" for n in _WHEEL_NAMES)
_STEER_RANGES = (RANGE_STEER_FRONT_RAD,) * 2 + (RANGE_STEER_REAR_RAD,) * 2


@dataclass(frozen=True, kw_only=True)
class ActuatorCommands:
    """Per-wheel requests in Wheel order: road-wheel steer angle [rad], motor torque [N·m].

    ``reverse`` is the driver's direction of travel (gear selector; not on the CAN bus, the scenarios
    drive forward): it decides which torque sign is braking, which fades out at standstill
    (MotorParams)."""

    steer_rad: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    torque_nm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    reverse: bool = False

    def __post_init__(self) -> None:
        steer = tuple(float(v) for v in self.steer_rad)
        torque = tuple(float(v) for v in self.torque_nm)
        if len(steer) != 4 or len(torque) != 4:
            raise ValueError("ActuatorCommands: steer_rad and torque_nm need 4 values (FL, FR, RL, RR)")
        if not all(math.isfinite(v) for v in steer + torque):
            raise ValueError(f"ActuatorCommands: non-finite value in {steer} / {torque}")
        object.__setattr__(self, "steer_rad", steer)
        object.__setattr__(self, "torque_nm", torque)
        object.__setattr__(self, "reverse", bool(self.reverse))


@dataclass(frozen=True, kw_only=True)
class DriverOutput:
    """The driver's noise-free outputs."""

    delta_sw_rad: float
    delta_sw_rate_radps: float
    a_x_req_mps2: float


@dataclass(frozen=True, kw_only=True)
class CourseStatus:
    """Referee's verdict so far. ``passed`` = completed, no cone strike, no spin, never off course. The peaks are
    of the true state, taken at each control period's end (|β| only above 1 m/s, where it means something)."""

    cone_strikes: int
    struck_cones: tuple[int, ...]
    spun: bool
    completed: bool
    progress: float
    max_abs_beta_rad: float
    max_abs_a_y_mps2: float = 0.0
    t_s: float
    off_course: bool = False

    @property
    def passed(self) -> bool:
        return self.completed and self.cone_strikes == 0 and not self.spun and not self.off_course


class Plant:
    """Pure plant emulator; see the module docstring."""

    def __init__(self, params: PlantParams | None = None, scenario: Scenario | None = None, *, seed: int = 0) -> None:
        self.params = params if params is not None else PlantParams()
        p = self.params
        self._dt = p.dt_s
        self._dt_ns = round(p.dt_s * 1e9)
        self._control_period_steps = p.control_period_steps
        self.vehicle = VehicleDynamics(p.vehicle, p.tyre, p.dt_s)
        self.steering = SteeringActuators(p.steering, p.dt_s)
        self.motors = InWheelMotors(p.motor, p.dt_s)
        self.driver = PreviewDriver(p.driver, p.dt_s)
        self._scenario = scenario
        self._seed = seed
        v = p.vehicle
        self._front_m = v.cg_to_front_bumper_m
        self._rear_m = v.body_length_m - v.cg_to_front_bumper_m
        self._half_width_m = 0.5 * v.body_width_m
        if scenario is not None:
            self.reset(scenario, seed=seed)

    # ----------------------------------------------------------------------------------------- setup
    def reset(
        self,
        scenario: Scenario | None = None,
        *,
        entry_speed_mps: float | None = None,
        mu: float | None = None,
        mu_est_bias: float = 0.0,
        seed: int | None = None,
        noise: bool = True,
    ) -> None:
        """Put the car at the course start (x = −approach, y = 0, ψ = 0) at entry speed, straight."""
        if scenario is not None:
            self._scenario = scenario
        sc = self._scenario
        if sc is None:
            raise ValueError("Plant.reset: no scenario given")
        v0 = sc.entry_speed_mps if entry_speed_mps is None else float(entry_speed_mps)
        if not (0.0 <= v0 <= 80.0):
            raise ValueError(f"Plant.reset: entry_speed_mps {v0} not in [0, 80]")
        self.mu = check_mu(sc.mu if mu is None else mu, "Plant.reset")
        self.mu_est_bias = float(mu_est_bias)
        if seed is not None:
            self._seed = seed
        self.rng = np.random.default_rng(self._seed)
        self.noise = bool(noise)
        self.entry_speed_mps = v0
        self.duration_s = sc.duration_at(v0)
        self.vehicle.reset(v0)
        self.vehicle.x = -sc.course.approach_m
        self.steering.reset()
        self.motors.reset()
        pv = self.params.vehicle
        road_load = (
            0.5 * pv.air_density_kgpm3 * pv.drag_area_m2 * v0 * v0
            + pv.rolling_resistance_coeff * pv.mass_kg * GRAVITY_MPS2
        )
        self.driver.reset(sc, v0, road_load / pv.mass_kg if v0 > 0.0 else 0.0)
        self._steps = 0
        self._cone_xs = [c[0] for c in sc.course.cones]
        self._struck: set[int] = set()
        self._spun = False
        self._off_course = False
        self._completed = False
        self._max_beta = 0.0
        self._max_a_y = 0.0

    @property
    def scenario(self) -> Scenario:
        if self._scenario is None:
            raise ValueError("Plant has no scenario; call reset(scenario)")
        return self._scenario

    # ------------------------------------------------------------------------------------------ time
    @property
    def t_ns(self) -> int:
        return self._steps * self._dt_ns

    @property
    def t_s(self) -> float:
        return self._steps * self._dt

    # ------------------------------------------------------------------------------------------ step
    def step(self, commands: ActuatorCommands) -> None:
        """Advance one physics step dt with the given actuator requests."""
        veh = self.vehicle
        steering, motors = self.steering, self.motors
        steering.step(commands.steer_rad)
        motors.step(commands.torque_nm, veh.omega, commands.reverse)
        veh.step(steering.angle_rad, motors.torque_nm, self.mu)
        steps = self._steps = self._steps + 1
        self.driver.step(steps * self._dt, veh.x, veh.y, veh.psi, veh.v_x)
        if steps % self._control_period_steps == 0:
            self._referee()

    def _referee(self) -> None:
        veh = self.vehicle
        sc = self._scenario
        course = sc.course
        if course.cones:
            for k in footprint_hits(
                veh.x,
                veh.y,
                veh.psi,
                course.cones,
                front_m=self._front_m,
                rear_m=self._rear_m,
                half_width_m=self._half_width_m,
                cone_radius_m=course.cone_radius_m,
                cone_xs=self._cone_xs,
            ):
                self._struck.add(k)
        speed = math.hypot(veh.v_x, veh.v_y)
        if speed > 1.0:
            beta = abs(math.atan2(veh.v_y, veh.v_x))
            self._max_beta = max(self._max_beta, beta)
            if beta > sc.spin_threshold_rad:
                self._spun = True
        self._max_a_y = max(self._max_a_y, abs(veh.a_y))
        if course.cones and abs(veh.y - course.y_centre(veh.x)) > sc.off_course_m:
            self._off_course = True
        if math.isfinite(course.end_x_m):
            if veh.x >= course.end_x_m:
                self._completed = True
        elif self.t_s >= self.duration_s - 1e-9:
            self._completed = True

    # --------------------------------------------------------------------------------------- outputs
    @property
    def state(self) -> VehicleState:
        return self.vehicle.snapshot()

    def kinetic_energy_j(self) -> float:
        return self.vehicle.kinetic_energy_j()

    def driver_output(self) -> DriverOutput:
        d = self.driver
        return DriverOutput(
            delta_sw_rad=d.steer_wheel_rad, delta_sw_rate_radps=d.steer_wheel_rate_radps, a_x_req_mps2=d.accel_req_mps2
        )

    @property
    def completed(self) -> bool:
        return self._completed

    def failure_flags(self) -> tuple[bool, bool, bool]:
        """(a cone struck, spun, off course) so far: the verdict bits of ``course_status`` without building it."""
        return bool(self._struck), self._spun, self._off_course

    def course_status(self) -> CourseStatus:
        course = self.scenario.course
        if math.isfinite(course.end_x_m):
            span = course.end_x_m + course.approach_m
            progress = (self.vehicle.x + course.approach_m) / span
        else:
            progress = self.t_s / self.duration_s
        return CourseStatus(
            cone_strikes=len(self._struck),
            struck_cones=tuple(sorted(self._struck)),
            spun=self._spun,
            completed=self._completed,
            progress=min(max(progress, 0.0), 1.0),
            max_abs_beta_rad=self._max_beta,
            max_abs_a_y_mps2=self._max_a_y,
            t_s=self.t_s,
            off_course=self._off_course,
        )

    def sensors(self) -> SensorSample:
        """Sample every sensor now; noise (if on) is drawn from the plant's generator in fixed order."""
        veh = self.vehicle
        sp = self.params.sensors
        v_x, a_x, a_y, r = veh.v_x, veh.a_x, veh.a_y, veh.r
        beta = 0.0 if abs(veh.v_x) + abs(veh.v_y) < 1e-6 else math.atan2(veh.v_y, abs(veh.v_x))
        wheels = list(veh.omega)
        if self.noise:
            z = self.rng.standard_normal(9).tolist()  # floats: the same arithmetic, without numpy scalars
            beta += sp.beta_sigma_rad * z[0]
            r += sp.yaw_rate_sigma_radps * z[1]
            a_y += sp.a_y_sigma_mps2 * z[2]
            v_x += sp.v_x_sigma_mps * z[3]
            a_x += sp.a_x_sigma_mps2 * z[4]
            for i in range(4):
                wheels[i] += sp.wheel_speed_sigma_radps * z[5 + i]
        sat: set[str] = set()
        d = self.driver
        steer = self.steering.angle_rad
        torque = self.motors.torque_nm
        mu_est = min(max(self.mu + self.mu_est_bias, sp.mu_est_min), sp.mu_est_max)
        return SensorSample(
            t_ns=self.t_ns,
            v_x_mps=clamp(float(v_x), RANGE_V_X_MPS, "v_x", sat),
            a_x_mps2=clamp(float(a_x), RANGE_ACCEL_MPS2, "a_x", sat),
            a_y_mps2=clamp(float(a_y), RANGE_ACCEL_MPS2, "a_y", sat),
            yaw_rate_radps=clamp(float(r), RANGE_YAW_RATE_RADPS, "yaw_rate", sat),
            beta_rad=clamp(float(beta), RANGE_BETA_RAD, "beta", sat),
            delta_sw_rad=clamp(d.steer_wheel_rad, RANGE_STEER_WHEEL_RAD, "delta_sw", sat),
            delta_sw_rate_radps=clamp(d.steer_wheel_rate_radps, RANGE_STEER_WHEEL_RATE_RADPS, "delta_sw_rate", sat),
            a_x_req_mps2=clamp(d.accel_req_mps2, RANGE_ACCEL_REQ_MPS2, "a_x_req", sat),
            steer_mode_req=self.scenario.steer_mode_req,
            wheel_speed_radps=tuple(
                clamp(float(wheels[i]), RANGE_WHEEL_SPEED_RADPS, _WHEEL_SPEED_SIGNALS[i], sat) for i in range(4)
            ),
            mu_est=clamp(mu_est, RANGE_MU_EST, "mu_est", sat),
            steer_actual_rad=tuple(clamp(steer[i], _STEER_RANGES[i], _STEER_SIGNALS[i], sat) for i in range(4)),
            torque_actual_nm=tuple(clamp(torque[i], RANGE_TORQUE_NM, _TORQUE_SIGNALS[i], sat) for i in range(4)),
            saturated_signals=frozenset(sat),
        )


def passthrough_commands(sensors: SensorSample, params: PlantParams) -> ActuatorCommands:
    """The "no controller" baseline: δ_f = δ_sw/i_w(v_x) on both fronts, rear 0, T = m·a_x,req·R/4 each,
    each torque clipped to the motor envelope at that wheel's measured speed."""
    delta_f = sensors.delta_sw_rad / params.driver.ratio_at(sensors.v_x_mps)
    lim_f = params.steering.limit_front_rad
    delta_f = min(max(delta_f, -lim_f), lim_f)
    t_each = params.vehicle.mass_kg * sensors.a_x_req_mps2 * params.tyre.rolling_radius_m / 4.0
    torques = []
    for w in sensors.wheel_speed_radps:
        lo, hi = params.motor.torque_bounds_nm(w)
        torques.append(min(max(t_each, lo), hi))
    return ActuatorCommands(steer_rad=(delta_f, delta_f, 0.0, 0.0), torque_nm=tuple(torques))


@dataclass(frozen=True, kw_only=True)
class TrajectoryLog:
    """Per-control-period log (numpy arrays; wheel arrays have shape (n, 4))."""

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    psi_rad: np.ndarray
    v_x_mps: np.ndarray
    v_y_mps: np.ndarray
    yaw_rate_radps: np.ndarray
    beta_rad: np.ndarray
    roll_rad: np.ndarray
    a_x_mps2: np.ndarray
    a_y_mps2: np.ndarray
    delta_sw_rad: np.ndarray
    steer_actual_rad: np.ndarray
    torque_actual_nm: np.ndarray
    wheel_speed_radps: np.ndarray
    wheel_load_n: np.ndarray
    sensor_beta_rad: np.ndarray
    sensor_yaw_rate_radps: np.ndarray
    sensor_a_y_mps2: np.ndarray


@dataclass(frozen=True, kw_only=True)
class SimResult:
    log: TrajectoryLog
    status: CourseStatus
    samples: tuple[SensorSample, ...] = field(default=(), repr=False)


ControllerFn = Callable[[SensorSample], ActuatorCommands]


def simulate(
    scenario: Scenario,
    controller_fn: ControllerFn | None = None,
    params: PlantParams | None = None,
    *,
    entry_speed_mps: float | None = None,
    mu: float | None = None,
    mu_est_bias: float = 0.0,
    seed: int = 0,
    noise: bool = False,
    duration_s: float | None = None,
    stop_on_failure: bool = False,
) -> SimResult:
    """Closed loop on simulated time: every control period (10 ms) sample the sensors, call
    ``controller_fn`` (default: pass-through), then hold its commands for the next 10 physics steps.
    Stops at completion, at the time budget, or (if ``stop_on_failure``) at a spin or cone strike."""
    params = params if params is not None else PlantParams()
    plant = Plant(params, scenario, seed=seed)
    plant.reset(scenario, entry_speed_mps=entry_speed_mps, mu=mu, mu_est_bias=mu_est_bias, seed=seed, noise=noise)
    if controller_fn is None:

        def controller_fn(s: SensorSample) -> ActuatorCommands:
            return passthrough_commands(s, params)

    t_end = plant.duration_s if duration_s is None else duration_s
    n_sub = params.control_period_steps
    rows: dict[str, list] = {name: [] for name in TrajectoryLog.__dataclass_fields__}
    n_cycles = math.ceil(t_end / (n_sub * params.dt_s) - 1e-9)
    veh = plant.vehicle
    for _ in range(n_cycles + 1):
        sample = plant.sensors()
        rows["t_s"].append(plant.t_s)
        rows["x_m"].append(veh.x)
        rows["y_m"].append(veh.y)
        rows["psi_rad"].append(veh.psi)
        rows["v_x_mps"].append(veh.v_x)
        rows["v_y_mps"].append(veh.v_y)
        rows["yaw_rate_radps"].append(veh.r)
        rows["beta_rad"].append(0.0 if abs(veh.v_x) + abs(veh.v_y) < 1e-6 else math.atan2(veh.v_y, abs(veh.v_x)))
        rows["roll_rad"].append(veh.phi)
        rows["a_x_mps2"].append(veh.a_x)
        rows["a_y_mps2"].append(veh.a_y)
        rows["delta_sw_rad"].append(plant.driver.steer_wheel_rad)
        rows["steer_actual_rad"].append(tuple(plant.steering.angle_rad))
        rows["torque_actual_nm"].append(tuple(plant.motors.torque_nm))
        rows["wheel_speed_radps"].append(tuple(veh.omega))
        rows["wheel_load_n"].append(tuple(veh.fz))
        rows["sensor_beta_rad"].append(sample.beta_rad)
        rows["sensor_yaw_rate_radps"].append(sample.yaw_rate_radps)
        rows["sensor_a_y_mps2"].append(sample.a_y_mps2)
        status = plant.course_status()
        if status.completed or plant.t_s >= t_end - 1e-9:
            break
        if stop_on_failure and (status.spun or status.cone_strikes):
            break
        commands = controller_fn(sample)
        for _ in range(n_sub):
            plant.step(commands)
    log = TrajectoryLog(**{k: np.asarray(v, dtype=float) for k, v in rows.items()})
    return SimResult(log=log, status=plant.course_status())
