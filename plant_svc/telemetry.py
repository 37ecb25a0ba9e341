"""The plant's Zenoh edge: state at 100 Hz, health at 1 Hz, events, and run control.

Run requests arrive on a worker thread (`hil/plant/run`), are checked there, relayed to the controller
when they name a strategy, and queued; the plant's own loop applies them at its next cycle boundary
(`apply_pending`), so the physics is never touched from another thread. There, too, a finished run is told
once: the ``run_end`` event and `on_run_end` (the service prints it) get the same line (hil.core.run_line).
"""

from __future__ import annotations

import math
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from hil.core.run_line import format_run_line
from hil.core.types import PlantMode
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.health import bus_load_pct, can_node_fields, period_stats
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.run import check_run_request
from hil.telemetry.topics import HEALTH, PLANT_STATE, RUN, RUN_INFO, STRATEGY
from hil.timing import histogram_us
from plant_svc.core.manoeuvres import SCENARIOS, get_scenario
from plant_svc.core.params import GRAVITY_MPS2
from plant_svc.node import PlantNode


@dataclass
class RunSettings:
    manoeuvre: str = "hdlc"
    speed_mps: float | None = 90 / 3.6
    mu: float | None = 0.85
    seed: int = 0
    noise: bool = True
    loop: bool = True
    loop_pause_cycles: int = 200


def plant_state(node: PlantNode, timestamp_ns: int) -> p.PlantState:
    """The ``hil/plant/state`` sample of the node's current cycle."""
    plant, veh, drv = node.plant, node.plant.vehicle, node.plant.driver
    sc = plant.scenario
    beta = 0.0 if abs(veh.v_x) + abs(veh.v_y) < 1e-6 else math.atan2(veh.v_y, abs(veh.v_x))
    preview_x = veh.x + max(veh.v_x, 0.0) * sc.preview_s
    status = plant.course_status()
    return p.PlantState(
        timestamp_ns=timestamp_ns, cycle=node.cycle, t_ns=plant.t_ns, x_m=veh.x, y_m=veh.y, psi_rad=veh.psi,
        v_x_mps=veh.v_x, v_y_mps=veh.v_y, yaw_rate_radps=veh.r, beta_rad=beta, a_x_mps2=veh.a_x,
        a_y_mps2=veh.a_y, roll_rad=veh.phi, steer_actual_rad=tuple(float(x) for x in plant.steering.angle_rad),
        wheel_speed_radps=tuple(float(x) for x in veh.omega),
        torque_actual_nm=tuple(float(x) for x in plant.motors.torque_nm), delta_sw_rad=drv.steer_wheel_rad,
        delta_sw_rate_radps=drv.steer_wheel_rate_radps, a_x_req_mps2=drv.accel_req_mps2,
        preview_x_m=preview_x, preview_y_m=sc.course.y_ref(preview_x), cone_strikes=status.cone_strikes,
        progress=status.progress, manoeuvre=sc.manoeuvre, plant_mode=node.mode, flags=int(node.flags()),
        mu=plant.mu, scenario=sc.name)


def run_verdict(status, time_budget_s: float) -> str:
    """How a finished run went, in words: passed, failed (what struck), or timed out short of the course end."""
    faults = [f"{status.cone_strikes} cone strike{'s' if status.cone_strikes != 1 else ''}"] if status.cone_strikes \
        else []
    faults += ["spun"] if status.spun else []
    faults += ["off course"] if status.off_course else []
    if status.passed:
        return "passed"
    if not status.completed:
        why = f"; {', '.join(faults)}" if faults else ""
        return (f"timed out at {status.progress * 100:.0f} % of the course (time budget {time_budget_s:.1f} s "
                f"spent){why}")
    return "failed: " + ", ".join(faults)


def run_end_line(node: PlantNode, run_id: int, manoeuvre: str) -> str:
    """The finished run's line: the plant's course status, and what the controller said during the run."""
    plant = node.plant
    status = plant.course_status()
    return format_run_line(
        run_id=run_id, manoeuvre=manoeuvre, speed_kmh=3.6 * plant.entry_speed_mps, mu=plant.mu,
        strategies=node.run_strategies, param_versions=node.run_param_versions,
        verdict=run_verdict(status, plant.duration_s), cones_struck=status.cone_strikes,
        peak_beta_deg=math.degrees(status.max_abs_beta_rad), peak_a_y_g=status.max_abs_a_y_mps2 / GRAVITY_MPS2)


class PlantTelemetry:
    def __init__(self, session: zenoh.Session, node: PlantNode, settings: RunSettings, *,
                 relay_strategy: bool = True, on_run_end: Callable[[str], None] | None = None):
        self.session = session
        self.node = node
        self.settings = settings
        self.relay_strategy = relay_strategy
        self.on_run_end = on_run_end         # the finished run's line, on the plant loop's thread
        self._run_manoeuvre = settings.manoeuvre
        self.publisher = TelemetryPublisher(session, "plant")
        self._requests: queue.Queue = queue.Queue()
        self.run_id = 0
        self._finished_cycles = 0
        self._server = rpc.Server(session, RUN, self._on_run)
        self._window_start_ns = time.monotonic_ns()
        self._periods: list[int] = []
        self._last_ns: int | None = None
        self._sent0 = self._rx0 = 0
        self.round_trips_ns: list[int] = []  # the service's list, shared (median per health window)
        self.lateness_ns: list[int] = []     # the service's list, shared (percentiles per health window)
        self.skipped_periods = lambda: 0     # the service's rate keeper's count (overruns)
        self.bus = None                      # the service's bus: its node's error state goes into the health

    # ---------------------------------------------------------------------------------- run control
    def _on_run(self, req: p.RunRequest) -> p.RunReply:
        now = time.monotonic_ns()
        reason = check_run_request(req, set(SCENARIOS))
        if reason is None and req.strategy is not None and self.relay_strategy:
            try:
                reply = rpc.call(self.session, STRATEGY, p.StrategyRequest(timestamp_ns=now, strategy=req.strategy),
                                 timeout_s=2.0)
                if not reply.accepted:
                    reason = f"controller refused the strategy: {reply.reason}"
            except (rpc.RemoteError, rpc.RequestTimeout) as exc:
                reason = f"controller did not take the strategy: {exc}"
        if reason is not None:
            return p.RunReply(timestamp_ns=now, accepted=False, reason=reason, plant_mode=self.node.mode,
                              run_id=self.run_id)
        self._requests.put(req)
        next_id = self.run_id + (1 if req.action is p.RunAction.START else 0)
        return p.RunReply(timestamp_ns=now, accepted=True, reason="", plant_mode=self.node.mode, run_id=next_id)

    def start_run(self) -> None:
        s = self.settings
        self.node.start(scenario=get_scenario(s.manoeuvre), entry_speed_mps=s.speed_mps, mu=s.mu, seed=s.seed,
                        noise=s.noise)
        self.run_id += 1
        self._finished_cycles = 0
        self._run_manoeuvre = s.manoeuvre
        plant = self.node.plant
        self.publisher.publish(RUN_INFO, p.RunInfo(
            timestamp_ns=time.monotonic_ns(), run_id=self.run_id, manoeuvre=s.manoeuvre,
            speed_mps=float(plant.entry_speed_mps), mu=float(plant.mu), seed=s.seed, noise=s.noise))
        self.publisher.event(p.Severity.INFO, "run_start",
                             f"run {self.run_id}: {s.manoeuvre} at {3.6 * (s.speed_mps or 0):.0f} km/h, mu {s.mu}")

    def apply_pending(self) -> None:
        """Called by the plant loop at each cycle boundary."""
        if self.node.mode is PlantMode.FINISHED and self._finished_cycles == 0:
            self._run_end()   # first: a request in this same boundary must not take the run's end away
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                break
            s = self.settings
            if req.manoeuvre:
                sc = get_scenario(req.manoeuvre)
                s.manoeuvre, s.speed_mps, s.mu = req.manoeuvre, sc.entry_speed_mps, sc.mu
            if req.speed_mps is not None:
                s.speed_mps = req.speed_mps
            if req.mu is not None:
                s.mu = req.mu
            if req.action is p.RunAction.START:
                self.start_run()
            elif req.action is p.RunAction.STOP:
                was_running = self.node.mode in (PlantMode.RUNNING, PlantMode.SAFE)
                self.node.stop()
                if was_running:  # a Stop on a finished or idle plant stops no run
                    self.publisher.event(p.Severity.INFO, "run_stop", f"run {self.run_id} stopped")
            else:
                self.node.start(scenario=get_scenario(s.manoeuvre), entry_speed_mps=s.speed_mps, mu=s.mu,
                                seed=s.seed, noise=s.noise)
                self.node.stop()
        if self.node.mode is PlantMode.FINISHED:
            self._finished_cycles += 1
            if self.settings.loop and self._finished_cycles >= self.settings.loop_pause_cycles:
                self.start_run()

    def _run_end(self) -> None:
        line = run_end_line(self.node, self.run_id, self._run_manoeuvre)
        passed = self.node.plant.course_status().passed
        self.publisher.event(p.Severity.INFO if passed else p.Severity.WARNING, "run_end", line)
        if self.on_run_end is not None:
            self.on_run_end(line)

    # ------------------------------------------------------------------------------------ publishing
    def on_cycle(self, node: PlantNode, stats) -> None:
        now = time.monotonic_ns()
        if self._last_ns is not None:
            self._periods.append(now - self._last_ns)
        self._last_ns = now
        self.publisher.publish(PLANT_STATE, plant_state(node, now))
        if now - self._window_start_ns >= 1_000_000_000:
            self._health(now, stats)

    def _health(self, now: int, stats) -> None:
        window_s = (now - self._window_start_ns) / 1e9
        ps = period_stats(self._periods)
        tx, rx = stats.frames_sent - self._sent0, stats.frames_received - self._rx0
        totals = self.node.rx.error_totals()
        self.publisher.publish(HEALTH, p.Health(
            timestamp_ns=now, service="plant", window_s=window_s, cycle=self.node.cycle,
            period_mean_us=ps.mean_us, period_jitter_us=ps.jitter_us, period_max_us=ps.max_us,
            late_cycles=ps.late, overruns=self.skipped_periods(), **self._timing_stats(),
            bus_load_pct=bus_load_pct(tx + rx, window_s), frames_rx_per_s=rx / window_s,
            frames_tx_per_s=tx / window_s,
            e2e_errors=sum(v for k, v in totals.items() if k not in ("timeout", "unknown_id")),
            timeouts=totals["timeout"], telemetry_dropped=self.publisher.stats.dropped,
            **can_node_fields(self.bus, stats)))
        self._window_start_ns, self._periods = now, []
        self._sent0, self._rx0 = stats.frames_sent, stats.frames_received

    def _timing_stats(self) -> dict:
        """Median and p99 round trip and wake-up lateness of the window, and their histograms (then cleared)."""
        out = {}
        for values, keys in ((self.round_trips_ns, ("latency_us", "latency_p99_us", "latency_hist")),
                             (self.lateness_ns, ("lateness_p50_us", "lateness_p99_us", "lateness_hist"))):
            if values:
                v = sorted(values)
                out[keys[0]] = v[len(v) // 2] / 1000
                out[keys[1]] = v[min(len(v) - 1, int(0.99 * len(v)))] / 1000
                out[keys[2]] = histogram_us(v)
                values.clear()
            else:
                out[keys[0]] = out[keys[1]] = float("nan")
        return out

    def close(self) -> None:
        self._server.close()
        self.publisher.close()
