"""A fake stack for dashboard development, demos and tests: no CAN, no plant or controller service.

``FakeStack`` runs one in-process loop at ``rate_hz`` that drives a kinematic bicycle along the chosen
scenario's reference line with the single-point preview driver of docs/design.md §10, and publishes
plausible ``hil/plant/state`` and ``hil/controller/state`` samples (plus 1 Hz health for both
services). It serves ``hil/plant/run`` and a real calibration plane over a real ``ParameterStore``,
which it commits at every cycle boundary, as the controller does.

It is a test double, not a model: the numbers are plausible in sign and size, not the paper's.
``python -m dashboard.devstack`` runs it on its own (as the plant and controller roles of the port plan).
"""

from __future__ import annotations

import argparse
import math
import threading
import time

import zenoh

from controller_svc.calibration import CalibrationServer, CommitNotifier
from controller_svc.params.store import ParameterStore
from hil.core.run_line import format_run_line
from hil.core.types import CtrlMode, PlantMode, Strategy
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.run import check_run_request
from hil.telemetry.session import open_session
from hil.telemetry.topics import CONTROLLER_STATE, HEALTH, PLANT_STATE, RUN
from hil.timing import histogram_us
from plant_svc.core.manoeuvres import SCENARIOS, get_scenario
from plant_svc.core.params import GRAVITY_MPS2

WHEELBASE_M = 3.05
WHEEL_RADIUS_M = 0.33


class FakeStack:
    def __init__(
        self,
        session: zenoh.Session,
        *,
        store: ParameterStore | None = None,
        rate_hz: float = 100.0,
        scenario: str = "hdlc",
        autostart: bool = True,
        serve_calibration: bool = True,
        loop_runs: bool = True,
        time_budget_s: float | None = None,
    ) -> None:
        """``loop_runs``: restart a finished run after 2 s (for demos), as if Start were pressed.
        ``time_budget_s``: end every run after this long (the plant's time budget; default: the scenario's
        ``duration_at``), so a test can have a run time out short of the course end."""
        self.session = session
        self.time_budget_s = time_budget_s
        self._counts = {"plant": {}, "controller": {}}  # add_counts(): cumulative health counters
        self.loop_runs = loop_runs
        self._finished_cycles = 0
        self.store = store if store is not None else ParameterStore()
        self.notifier = CommitNotifier()
        self.rate_hz = rate_hz
        self.dt_s = 1.0 / rate_hz
        self._lock = threading.Lock()
        self.scenario = get_scenario(scenario)
        self.speed_mps = self.scenario.entry_speed_mps
        self.mu = self.scenario.mu
        self.strategy = Strategy.PROPOSED
        self.ctrl_mode = CtrlMode.NORMAL  # tests set DEGRADED: the controller then publishes references of 0
        self.mode = PlantMode.RUNNING if autostart else PlantMode.IDLE
        self.run_id = 1 if autostart else 0
        self.cycle = 0
        self._reset_state()
        self.plant_pub = TelemetryPublisher(session, "plant")
        self.ctrl_pub = TelemetryPublisher(session, "controller")
        self._run_server = rpc.Server(session, RUN, self._on_run)
        self.calib = CalibrationServer(session, self.store, notifier=self.notifier) if serve_calibration else None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._periods: list[float] = []
        self._lateness_ns: list[int] = []  # how late this loop woke after each deadline, since the last health

    def _reset_state(self) -> None:
        self.t_s = 0.0
        self.x_m = -self.scenario.course.approach_m
        self.y_m = 0.0
        self.psi_rad = 0.0
        self.delta_f_rad = 0.0
        self.spin_rad = [0.0] * 4
        self.strikes = 0
        self.peak_a_y_mps2 = 0.0

    # --- run control -------------------------------------------------------------------------------
    def _on_run(self, req: p.RunRequest) -> p.RunReply:
        reason = check_run_request(req, set(SCENARIOS))
        now = time.monotonic_ns()
        with self._lock:
            if reason is None and req.action is p.RunAction.START and self.mode is PlantMode.RUNNING:
                reason = "a run is already in progress; stop it first"
            if reason is not None:
                return p.RunReply(timestamp_ns=now, accepted=False, reason=reason, plant_mode=self.mode,
                                  run_id=self.run_id)
            if req.manoeuvre:
                self.scenario = get_scenario(req.manoeuvre)
                self.speed_mps, self.mu = self.scenario.entry_speed_mps, self.scenario.mu
            if req.speed_mps is not None:
                self.speed_mps = req.speed_mps
            if req.mu is not None:
                self.mu = req.mu
            if req.strategy is not None:
                self.strategy = req.strategy
            if req.action is p.RunAction.START:
                self._reset_state()
                self.mode = PlantMode.RUNNING
                self.run_id += 1
                self._event_run_start()
            elif req.action is p.RunAction.STOP:
                if self.mode is PlantMode.RUNNING:
                    self.plant_pub.event(p.Severity.INFO, "run_stop", f"run {self.run_id} stopped")
                self.mode = PlantMode.IDLE
            else:
                self._reset_state()
                self.mode = PlantMode.IDLE
            return p.RunReply(timestamp_ns=now, accepted=True, reason="", plant_mode=self.mode, run_id=self.run_id)

    def _event_run_start(self) -> None:
        self.plant_pub.event(p.Severity.INFO, "run_start", f"run {self.run_id}: {self.scenario.name} at "
                             f"{3.6 * self.speed_mps:.0f} km/h, mu {self.mu}")

    def add_counts(self, service: str, **counts: int) -> None:
        """Fault injection for tests: raise cumulative Health counters (e2e_errors, timeouts, overruns, ...)
        of ``service`` ("plant" or "controller") from the next health on."""
        with self._lock:
            for k, n in counts.items():
                self._counts[service][k] = self._counts[service].get(k, 0) + n

    def _budget_s(self) -> float:
        return self.time_budget_s if self.time_budget_s is not None else self.scenario.duration_at(self.speed_mps)

    # --- one cycle ---------------------------------------------------------------------------------
    def step(self) -> None:
        """Commit calibration, advance the model one cycle (if running), publish both states."""
        self.notifier.notify(self.store.commit())
        smc = self.store.snapshot()
        with self._lock:
            self._advance()
            plant, ctrl = self._payloads(smc)
        self.plant_pub.publish(PLANT_STATE, plant)
        self.ctrl_pub.publish(CONTROLLER_STATE, ctrl)
        self.cycle += 1

    def _advance(self) -> None:
        sc, dt, v = self.scenario, self.dt_s, self.speed_mps
        if self.mode is PlantMode.FINISHED and self.loop_runs:
            self._finished_cycles += 1
            if self._finished_cycles >= 2 * self.rate_hz:
                self._finished_cycles = 0
                self._reset_state()
                self.mode = PlantMode.RUNNING
                self.run_id += 1
                self._event_run_start()
        if self.mode is not PlantMode.RUNNING:
            self.yaw_rate = 0.0
            return
        T = sc.preview_s
        self.preview = (self.x_m + v * T, sc.course.y_ref(self.x_m + v * T))
        a_y_des = 2.0 * (self.preview[1] - self.y_m - v * T * self.psi_rad) / (T * T)
        a_y_des = max(-self.mu * 9.81, min(self.mu * 9.81, a_y_des))
        delta_des = WHEELBASE_M / max(v * v, 1.0) * a_y_des
        self.delta_f_rad += (delta_des - self.delta_f_rad) * dt / 0.15
        self.yaw_rate = v * self.delta_f_rad / WHEELBASE_M
        self.psi_rad += self.yaw_rate * dt
        self.x_m += v * math.cos(self.psi_rad) * dt
        self.y_m += v * math.sin(self.psi_rad) * dt
        self.t_s += dt
        for i in range(4):
            self.spin_rad[i] = (self.spin_rad[i] + v / WHEEL_RADIUS_M * dt) % (2 * math.pi)
        self.peak_a_y_mps2 = max(self.peak_a_y_mps2, abs(v * getattr(self, "yaw_rate", 0.0)))
        completed = self.x_m > sc.course.end_x_m or (sc.duration_s is not None and self.t_s > sc.duration_s)
        if completed or self.t_s >= self._budget_s():
            self.mode = PlantMode.FINISHED
            # What the plant should say (plant_svc/telemetry.py says "0 cone strikes" for a timeout).
            verdict = "passed" if completed else (f"timed out at {self._progress() * 100:.0f} % of the course "
                                                  f"(time budget {self._budget_s():.1f} s spent)")
            line = format_run_line(run_id=self.run_id, manoeuvre=sc.name, speed_kmh=3.6 * v, mu=self.mu,
                                   strategies=(int(self.strategy),), param_versions=(self.store.version,) * 2,
                                   verdict=verdict, cones_struck=0, peak_beta_deg=0.0,   # the fake has no sideslip
                                   peak_a_y_g=self.peak_a_y_mps2 / GRAVITY_MPS2)
            self.plant_pub.event(p.Severity.INFO if completed else p.Severity.WARNING, "run_end", line)

    def _payloads(self, params) -> tuple[p.PlantState, p.ControllerState]:
        now = time.monotonic_ns()
        v = self.speed_mps
        r = getattr(self, "yaw_rate", 0.0)
        df = self.delta_f_rad
        lam = params.smc.reaching_gain_lambda_1ps
        dr = -0.3 * df if v > 15 else -0.5 * df
        beta = 1.65 / WHEELBASE_M * df - 0.1 * r
        a_y = v * r
        t_ns = round(self.t_s * 1e9)
        px, py = getattr(self, "preview", (self.x_m, 0.0))
        progress = self._progress()
        torque = 80.0 + 15.0 * a_y
        torques = (torque - 40 * r, torque + 40 * r, torque - 60 * r, torque + 60 * r)
        w = v / WHEEL_RADIUS_M
        plant = p.PlantState(
            timestamp_ns=now, cycle=self.cycle, t_ns=t_ns, x_m=self.x_m, y_m=self.y_m, psi_rad=self.psi_rad,
            v_x_mps=v, v_y_mps=v * beta, yaw_rate_radps=r, beta_rad=beta, a_x_mps2=0.0, a_y_mps2=a_y,
            roll_rad=-0.008 * a_y, steer_actual_rad=(df, df, dr, dr), wheel_speed_radps=(w, w, w, w),
            torque_actual_nm=torques, delta_sw_rad=16.0 * df, delta_sw_rate_radps=0.0, a_x_req_mps2=0.0,
            preview_x_m=px, preview_y_m=py, cone_strikes=self.strikes, progress=progress,
            manoeuvre=self.scenario.manoeuvre, plant_mode=self.mode, flags=0, mu=self.mu, scenario=self.scenario.name,
        )
        ref = v * df / (WHEELBASE_M * (1.0 + 0.0015 * v * v)) if self.ctrl_mode is CtrlMode.NORMAL else 0.0
        s = r - ref
        eta_4wd = max(0.0, min(1.0, abs(s) * lam))
        ctrl = p.ControllerState(
            timestamp_ns=now, cycle=self.cycle, t_ns=t_ns, strategy=self.strategy, mode=self.ctrl_mode,
            fault_flags=0, param_version=self.store.version, compute_time_us=180.0,
            steer_cmd_rad=(df, df, dr, dr), torque_cmd_nm=torques, steering_ratio=16.0, delta_f_driver_rad=df,
            beta_ref_rad=0.0, omega_r_ref_radps=ref, sliding_s=s, delta_mz_nm=-lam * 200.0 * s,
            eta_4wd=eta_4wd, eta_fws=1.0 - 0.5 * eta_4wd, eta_rws=0.5 * eta_4wd,
            omega_r_max_radps=0.85 * self.mu * 9.81 / max(v, 1.0), delta_f_max_rad=math.radians(30.0),
        )
        return plant, ctrl

    def _progress(self) -> float:
        course = self.scenario.course
        if math.isfinite(course.end_x_m):
            span = max(course.end_x_m + course.approach_m, 1.0)
            return min(max((self.x_m + course.approach_m) / span, 0.0), 1.0)
        return min(max(self.t_s / self._budget_s(), 0.0), 1.0)

    def publish_health(self) -> None:
        now = time.monotonic_ns()
        periods = self._periods[-int(self.rate_hz):] or [self.dt_s]
        mean = sum(periods) / len(periods)
        std = math.sqrt(sum((x - mean) ** 2 for x in periods) / len(periods))
        late = sorted(self._lateness_ns)
        self._lateness_ns = []
        timing = {}
        if late:
            timing = dict(lateness_p50_us=late[len(late) // 2] / 1000,
                          lateness_p99_us=late[min(len(late) - 1, int(0.99 * len(late)))] / 1000,
                          lateness_hist=histogram_us(late))
        with self._lock:
            counts = {k: dict(v) for k, v in self._counts.items()}
        for pub in (self.plant_pub, self.ctrl_pub):
            extra = counts[pub.service]
            pub.publish(HEALTH, p.Health(
                timestamp_ns=now, service=pub.service, window_s=1.0, cycle=self.cycle, period_mean_us=mean * 1e6,
                period_jitter_us=std * 1e6, period_max_us=max(periods) * 1e6,
                late_cycles=sum(1 for x in periods if x > 1.5 * self.dt_s), overruns=extra.get("overruns", 0),
                latency_us=float("nan"), bus_load_pct=31.0, frames_rx_per_s=800.0, frames_tx_per_s=800.0,
                e2e_errors=extra.get("e2e_errors", 0), timeouts=extra.get("timeouts", 0),
                telemetry_dropped=pub.stats.dropped + extra.get("telemetry_dropped", 0),
                **{k: v for k, v in extra.items() if k in ("deadline_cycles", "held_cycles", "degraded_cycles")},
                **(timing if pub is self.plant_pub else {})))

    # --- loop --------------------------------------------------------------------------------------
    def _run(self) -> None:
        period_ns = round(self.dt_s * 1e9)
        next_ns = time.monotonic_ns()
        last_ns = next_ns
        next_health = next_ns
        while not self._stop.is_set():
            woke = time.monotonic_ns()
            self._lateness_ns.append(woke - next_ns)
            self.step()
            now = time.monotonic_ns()
            self._periods.append((now - last_ns) / 1e9)
            del self._periods[:-500]
            last_ns = now
            if now >= next_health:
                self.publish_health()
                next_health = now + 1_000_000_000
            next_ns += period_ns
            delay = (next_ns - time.monotonic_ns()) / 1e9
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_ns = time.monotonic_ns()

    def start(self) -> FakeStack:
        self._thread = threading.Thread(target=self._run, name="fake-stack", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self.calib is not None:
            self.calib.close()
        self._run_server.close()
        self.plant_pub.close()
        self.ctrl_pub.close()


def main(argv: list[str] | None = None) -> int:

    ap = argparse.ArgumentParser(prog="python -m dashboard.devstack", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="hdlc", choices=sorted(SCENARIOS))
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--listen", action="append", help="Zenoh listen endpoint (repeatable)")
    ap.add_argument("--connect", action="append", help="Zenoh connect endpoint (repeatable)")
    ap.add_argument("--duration-s", type=float, default=None, help="exit after this long (default: run until Ctrl-C)")
    args = ap.parse_args(argv)
    session = open_session("plant", listen=args.listen, connect=args.connect, config_file=None)
    stack = FakeStack(session, scenario=args.scenario, rate_hz=args.rate_hz).start()
    try:
        if args.duration_s is None:
            while True:
                time.sleep(1.0)
        else:
            time.sleep(args.duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        stack.close()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
