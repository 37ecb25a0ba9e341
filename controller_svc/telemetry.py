"""The controller's Zenoh edge: state at 100 Hz, health at 1 Hz, the calibration plane, strategy switching, and
an event for each deadline cycle that ran on part of a late plant cycle (`ControllerNode.deadline_frames`).

Everything here runs off the hot path: `on_cycle` builds one payload and enqueues it (the publisher's own
thread does the put), queries are answered on worker threads, and a strategy switch or a calibration write
only takes effect at the controller's next cycle boundary.
"""

from __future__ import annotations

import time

import zenoh

from controller_svc.calibration import CalibrationServer, CommitNotifier
from controller_svc.node import DEADLINE_EVENT, ControllerNode, deadline_event_message
from controller_svc.params.store import CommitResult
from hil.core.types import Strategy
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.health import bus_load_pct, can_node_fields, period_stats
from hil.telemetry.publisher import TelemetryPublisher
from hil.telemetry.topics import CALIB_LOG, CONTROLLER_STATE, HEALTH, STRATEGY

# changes of the reference page: the calibration plane's copy and XCP's COPY_CAL_PAGE into page 1
REFERENCE_PAGE_OPS = ("copy_working_to_reference", "copy_cal_page")


class ControllerTelemetry:
    def __init__(self, session: zenoh.Session, node: ControllerNode, *, param_dir: str | None = None):
        self.node = node
        self.notifier = CommitNotifier()
        self.publisher = TelemetryPublisher(session, "controller")
        node.on_commit = self._on_commit
        self.calibration = CalibrationServer(session, node.store, notifier=self.notifier, param_dir=param_dir,
                                             on_change=self.on_calibration)
        self._strategy_server = rpc.Server(session, STRATEGY, self._on_strategy)
        self._window_start_ns = time.monotonic_ns()
        self._periods: list[int] = []
        self._last_cycle_ns: int | None = None
        self._rx0 = self._tx0 = 0
        self.bus = None   # the service's bus: its node's error state goes into the health

    def _on_strategy(self, req: p.StrategyRequest) -> p.StrategyReply:
        name = Strategy(req.strategy).name.lower()
        try:
            self.node.request_strategy(name)
        except KeyError as exc:
            return p.StrategyReply(timestamp_ns=time.monotonic_ns(), accepted=False, reason=str(exc),
                                   strategy=req.strategy)
        self.publisher.event(p.Severity.INFO, "strategy", f"strategy {name} from the next cycle")
        return p.StrategyReply(timestamp_ns=time.monotonic_ns(), accepted=True, reason="", strategy=req.strategy)

    def _on_commit(self, result: CommitResult, cycle: int) -> None:
        """Controller thread, after each commit: the calibration log entries of the applied changes."""
        self.notifier.notify(result)
        if result.applied:
            now = time.monotonic_ns()
            for c in result.changes:
                self.publisher.publish(CALIB_LOG, p.CalibChange(
                    timestamp_ns=now, parameter=c.name, old=c.old, new=c.new, page="working", source=c.source,
                    version=result.version, cycle=cycle, op=c.op))

    def on_calibration(self, op: str, detail: dict) -> None:
        if op in REFERENCE_PAGE_OPS:  # the reference page is never committed: its changes are logged here
            now = time.monotonic_ns()
            for name, (old, new) in detail["changes"].items():
                self.publisher.publish(CALIB_LOG, p.CalibChange(
                    timestamp_ns=now, parameter=name, old=old, new=new, page="reference", source=detail["source"],
                    version=detail["version"], cycle=-1, op=op))
            detail = {"count": len(detail["changes"]), "source": detail["source"]}
        self.publisher.event(p.Severity.INFO, f"calib_{op}", str(detail)[:500])

    def on_cycle(self, node: ControllerNode, stats) -> None:
        rec = node.last
        now = time.monotonic_ns()
        if self._last_cycle_ns is not None:
            self._periods.append(now - self._last_cycle_ns)
        self._last_cycle_ns = now
        self.publisher.publish(CONTROLLER_STATE, p.controller_state_from(
            rec.telemetry, timestamp_ns=now, cycle=rec.cycle, param_version=rec.param_version,
            compute_time_us=rec.compute_us, steer_cmd_rad=rec.commands.steer_rad,
            torque_cmd_nm=rec.commands.torque_nm))
        if node.deadline_frames:  # what this cycle ran on, which a recording's bus order does not show
            self.publisher.event(p.Severity.WARNING, DEADLINE_EVENT,
                                 deadline_event_message(rec.cycle, node.deadline_frames))
        if now - self._window_start_ns >= 1_000_000_000:
            self._health(now, stats)

    def _health(self, now: int, stats) -> None:
        window_s = (now - self._window_start_ns) / 1e9
        ps = period_stats(self._periods)
        totals = self.node.rx.error_totals()
        rx, tx = stats.frames_received - self._rx0, stats.frames_sent - self._tx0
        self.publisher.publish(HEALTH, p.Health(
            timestamp_ns=now, service="controller", window_s=window_s, cycle=self.node.cycles,
            period_mean_us=ps.mean_us, period_jitter_us=ps.jitter_us, period_max_us=ps.max_us,
            late_cycles=ps.late, overruns=self.node.overruns, deadline_cycles=stats.deadline_cycles,
            held_cycles=self.node.held_cycles, degraded_cycles=self.node.degraded_cycles,
            latency_us=float("nan"), bus_load_pct=bus_load_pct(rx + tx, window_s),
            frames_rx_per_s=rx / window_s, frames_tx_per_s=tx / window_s,
            e2e_errors=sum(v for k, v in totals.items() if k not in ("timeout", "unknown_id")),
            timeouts=totals["timeout"], telemetry_dropped=self.publisher.stats.dropped,
            **can_node_fields(self.bus, stats)))
        self._window_start_ns, self._periods = now, []
        self._rx0, self._tx0 = stats.frames_received, stats.frames_sent

    def close(self) -> None:
        self._strategy_server.close()
        self.calibration.close()
        self.publisher.close()
