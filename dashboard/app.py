"""The HIL dashboard: a viser web app over the Zenoh telemetry and calibration planes.

``Dashboard`` composes the panels (``dashboard.panels``: scene, plots, status, timing, run, replay, record,
calibration; each owns its widgets and its update from ``dashboard.model``), runs the threads and calls the panels
from its frame loop.

* The push rate adapts to the slowest page (``probe_pages``: a localStorage read answered from the page's render
  loop times how far behind it is; ``dashboard.model.AdaptiveRate``), shown as "page lag" and "push" in the banner.
* Live plots go at up to ``plot_hz``; status, trail, replay, recorder, timing and the run's outcome at most every
  ``SLOW_PERIOD_S`` whatever the push rate.

Threads: Zenoh callbacks only queue bytes (``TelemetrySubscriber``); one render thread drains, decodes and pushes
batched updates inside ``server.atomic()``; one calibration thread lists the controller's parameters until it
answers; a refresh thread per new parameter version reads the values back; calibration, run, recorder and replay
requests go to one control worker thread (viser's callback returns at once); a page-probe thread times the pages
once a second and sets ``push_hz``; with a ``bus_channel``, a bus thread asks that local bus's broker for its
measured load once a second (hil.busctl; a timed broker answers, an instant one or none leaves it unmeasured).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import viser
import zenoh

from controller_svc.calibration import CalibrationClient
from dashboard.auth import DashboardAuth
from dashboard.model import (
    PAGE_PROBE_S,
    PAGE_PROBE_TIMEOUT_S,
    AdaptiveRate,
    BusLoad,
    DashboardModel,
    Finding,
    PageLag,
)
from dashboard.panels import PanelContext
from dashboard.panels.calibration import CalibrationPanel
from dashboard.panels.plots import PLOT_HZ, PlotsPanel
from dashboard.panels.record import RecordPanel
from dashboard.panels.replay import ReplayPanel
from dashboard.panels.run import RunPanel
from dashboard.panels.scene import ScenePanel
from dashboard.panels.status import StatusPanel
from dashboard.panels.timing import TimingPanel
from hil import busctl
from hil.telemetry.publisher import TelemetrySubscriber
from hil.telemetry.run import RunClient
from hil.telemetry.topics import CONTROLLER_STATE, EVENTS, HEALTH, PLANT_STATE, RECORDER_STATUS, REPLAY_STATUS

log = logging.getLogger(__name__)

SLOW_PERIOD_S = 0.2  # status, trail, replay, recorder, timing: at most 5 Hz whatever the push rate
BUS_POLL_S = 1.0


def read_bus_load(channel: str, window_s: float) -> BusLoad | None:
    """What the broker of the local bus `channel` measured over its last `window_s` (hil.busctl.stats); None where
    no broker answers or its bus is instant (bit rate 0: no wire, nothing measured)."""
    try:
        st = busctl.stats(channel, window_ms=window_s * 1000)
    except busctl.BusCtlError:
        return None
    return BusLoad(channel, st["load_pct"], st["busy_pct"], st["window_ns"], st["window_bits"], st["bitrate_bps"],
                   st["error_frames"], time.monotonic_ns())


@dataclass(frozen=True)
class Panels:
    replay: ReplayPanel
    status: StatusPanel
    plots: PlotsPanel
    timing: TimingPanel
    run: RunPanel
    calibration: CalibrationPanel
    record: RecordPanel
    scene: ScenePanel


def _alias(panel: str, name: str) -> property:
    """``Dashboard.<x>``: ``panels.<panel>.<name>``, read-only (the names tests and scripts use)."""
    return property(lambda self: getattr(getattr(self.panels, panel), name),
                    doc=f"panels.{panel}.{name}")


class Dashboard:
    """Build the GUI on ``server`` and keep it fed from ``session``. ``start()`` runs the threads."""

    def __init__(
        self,
        server: viser.ViserServer,
        session: zenoh.Session,
        *,
        frame_hz: float = 25.0,
        window_s: float = 10.0,
        plot_points: int = 250,
        scenario: str = "hdlc",
        calib_timeout_s: float = 3.0,
        control_timeout_s: float = 3.0,
        run_settle_s: float = 3.0,
        adaptive_rate: bool = True,
        plot_hz: float = PLOT_HZ,
        light_scene: bool = True,
        token: str | None = None,
        bus_channel: str | None = None,
        bus_window_s: float = 1.0,
    ) -> None:
        """``token``: the shared token; with one, only pages that entered it may change anything (dashboard.auth).
        ``bus_channel``: the local bus whose broker's measured load (over ``bus_window_s``) the Status tab shows."""
        self.server = server
        self.auth = DashboardAuth(server, token)
        self.session = session
        self.frame_hz = frame_hz  # the highest push rate; push_hz follows the pages (adaptive_rate)
        self.adaptive_rate = adaptive_rate
        self.push_hz = frame_hz
        self.rate = AdaptiveRate(frame_hz)
        self.page_lag = PageLag()
        self.window_s = window_s
        self.bus_channel = bus_channel
        self.bus_window_s = bus_window_s
        self.model = DashboardModel(window_s=window_s)
        self.calib = CalibrationClient(session, timeout_s=calib_timeout_s, source="dashboard")
        self.run_client = RunClient(session)
        self.subs = {
            "plant": TelemetrySubscriber(session, PLANT_STATE),
            "ctrl": TelemetrySubscriber(session, CONTROLLER_STATE),
            "health": TelemetrySubscriber(session, HEALTH, service="*"),
            "events": TelemetrySubscriber(session, EVENTS, service="*"),
            "recorder": TelemetrySubscriber(session, RECORDER_STATUS, capacity=64),
            "replay": TelemetrySubscriber(session, REPLAY_STATUS, capacity=64),
        }
        self.frames = 0
        self._last_slow_s = -math.inf
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # The clock is this module's `time` as it is now (a test replaces it to drive frames on a clock of its own).
        ctx = PanelContext(server=server, model=self.model, auth=self.auth, submit=self._submit, stop=self._stop,
                           clock=time)
        self.panels = self._build_panels(ctx, scenario=scenario, window_s=window_s, plot_points=plot_points,
                                         plot_hz=plot_hz, control_timeout_s=control_timeout_s,
                                         run_settle_s=run_settle_s, light_scene=light_scene)

    def _build_panels(self, ctx: PanelContext, *, scenario: str, window_s: float, plot_points: int, plot_hz: float,
                      control_timeout_s: float, run_settle_s: float, light_scene: bool) -> Panels:
        """The control panel top down: the replay marker (hidden), the status banner, the tabs, the camera switch."""
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        replay = ReplayPanel(ctx, self.session, timeout_s=control_timeout_s)
        status = StatusPanel(ctx, page_lag=self.page_lag, push_hz=self._push_hz)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Plots"):
            plots = PlotsPanel(ctx, window_s=window_s, plot_points=plot_points, plot_hz=plot_hz, push_hz=self._push_hz)
        with tabs.add_tab("Status"):
            status.build_tab()
        with tabs.add_tab("Timing"):
            timing = TimingPanel(ctx)
        with tabs.add_tab("Run"):
            run = RunPanel(ctx, self.run_client, scenario, settle_s=run_settle_s)
        with tabs.add_tab("Calibration"):
            calibration = CalibrationPanel(ctx, self.calib)
        with tabs.add_tab("Record"):
            record = RecordPanel(ctx, self.session, timeout_s=control_timeout_s)
        self.tabs = tabs
        scene = ScenePanel(ctx, scenario, light_scene=light_scene)
        return Panels(replay=replay, status=status, plots=plots, timing=timing, run=run, calibration=calibration,
                      record=record, scene=scene)

    def _push_hz(self) -> float:
        return self.push_hz  # read at each use: the probe thread changes it

    # --- what tests and scripts read and drive, where it lives now -----------------------------------------
    params = _alias("calibration", "params")
    calib_status = _alias("calibration", "status")
    calib_table = _alias("calibration", "table")
    calib_search = _alias("calibration", "search")
    calib_diff = _alias("calibration", "diff")
    last_calib_error = _alias("calibration", "last_error")
    apply_changes = _alias("calibration", "apply_changes")
    pending_changes = _alias("calibration", "pending_changes")
    refresh_params = _alias("calibration", "refresh")
    plots = _alias("plots", "plots")
    plot_pause = _alias("plots", "pause")
    plot_whole = _alias("plots", "whole")
    plot_scrub = _alias("plots", "scrub")
    plot_info = _alias("plots", "info")
    plot_stride = _alias("plots", "stride")
    plot_updates = _alias("plots", "updates")
    status_html = _alias("status", "banner")
    health_html = _alias("status", "health")
    events_html = _alias("status", "events")
    timing_html = _alias("timing", "html")
    timing_plot = _alias("timing", "plot")
    run_manoeuvre = _alias("run", "manoeuvre")
    run_speed = _alias("run", "speed")
    run_mu = _alias("run", "mu")
    run_strategy = _alias("run", "strategy")
    run_reply = _alias("run", "reply")
    run_outcome_html = _alias("run", "outcome")
    last_run_reply = _alias("run", "last_reply")
    send_run = _alias("run", "send")
    replay_banner = _alias("replay", "banner")
    replay_folder = _alias("replay", "folder")
    replay_label = _alias("replay", "label")
    replay_timeline = _alias("replay", "timeline")
    replay_speed = _alias("replay", "speed")
    replay_reply = _alias("replay", "reply")
    replay_control = _alias("replay", "control")
    seek_replay = _alias("replay", "seek")
    rec_status = _alias("record", "status")
    rec_reply = _alias("record", "reply")
    recorder_control = _alias("record", "control")
    follow = _alias("scene", "follow")

    # --- the frame loop --------------------------------------------------------------------------------------
    def _drain(self) -> None:
        m = self.model
        for r in self.subs["ctrl"].drain():
            m.ingest_controller(r.payload, r.receive_ns)
        for r in self.subs["plant"].drain():
            m.ingest_plant(r.payload, r.receive_ns)
        for r in self.subs["health"].drain():
            m.ingest_health(r.payload, r.receive_ns)
        for r in self.subs["events"].drain():
            m.ingest_event(r.payload)
        for r in self.subs["recorder"].drain():
            m.ingest_recorder(r.payload, r.receive_ns)
        for r in self.subs["replay"].drain():
            m.ingest_replay(r.payload, r.receive_ns)

    def tick(self) -> None:
        """One frame: drain, ingest, push. Called by the render thread (or a test)."""
        self._drain()
        m, panels = self.model, self.panels
        st = m.plant
        with self.server.atomic():
            if st is not None:
                panels.scene.update(st)
                panels.replay.place_label(st)
            panels.plots.update()
            now_s = time.monotonic()
            if now_s - self._last_slow_s >= SLOW_PERIOD_S:
                self._last_slow_s = now_s
                panels.run.update()
                panels.scene.update_trail()
                panels.status.update()
                panels.replay.update()
                panels.record.update()
                panels.timing.update()
        if m.ctrl is not None and panels.calibration.stale(m.ctrl.param_version):
            self._spawn(panels.calibration.refresh)
        self.frames += 1

    def _render_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:
                log.exception("dashboard frame failed")
            next_t += 1.0 / self.push_hz  # adaptive: follows the slowest rendering page (probe_pages)
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0
            self._stop.wait(delay)

    # --- page-side lag --------------------------------------------------------------------------------------
    def probe_pages(self, clients=None) -> None:
        """Ask every page for a localStorage key and time the answer: the page answers from its render loop,
        so the round trip is how far behind the page applies what is pushed. Then set the push rate."""
        clients = list(self.server.get_clients().values()) if clients is None else clients
        for client in clients:
            t0 = time.monotonic_ns()
            try:
                client.local_storage.get_item("hil-page-probe", timeout=PAGE_PROBE_TIMEOUT_S)
            except TimeoutError:
                self.page_lag.stalled(client.client_id, time.monotonic_ns())
                continue
            except Exception:  # the page went away meanwhile
                continue
            now = time.monotonic_ns()
            self.page_lag.add(client.client_id, (now - t0) / 1e9, now)
        if self.adaptive_rate:
            self.push_hz = self.rate.update(self.page_lag.slowest_s(time.monotonic_ns()))

    def _probe_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.probe_pages()
            except Exception:
                log.exception("page probe failed")
            self._stop.wait(PAGE_PROBE_S)

    # --- the bus's measured load ---------------------------------------------------------------------------
    def poll_bus(self) -> None:
        """The broker's figures for ``bus_channel`` into the model (None where no timed broker answers)."""
        self.model.ingest_bus(read_bus_load(self.bus_channel, self.bus_window_s))

    def _bus_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll_bus()
            except Exception:
                log.exception("bus load poll failed")
            self._stop.wait(BUS_POLL_S)

    # --- the control worker and the threads -----------------------------------------------------------------
    def _submit(self, job: Callable[[], None]) -> None:
        """Run ``job`` on the control worker (viser's callback thread returns at once)."""
        self._jobs.put(job)

    def _control_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None or self._stop.is_set():
                return
            try:
                job()
            except Exception:
                log.exception("dashboard control request failed")

    def _spawn(self, fn) -> None:
        threading.Thread(target=fn, daemon=True).start()

    def start(self) -> Dashboard:
        for target, name in ((self._render_loop, "dashboard-render"),
                             (self.panels.calibration.connect, "dashboard-calib"),
                             (self._control_loop, "dashboard-control"),
                             (self._probe_loop, "dashboard-page-probe")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if self.bus_channel:
            t = threading.Thread(target=self._bus_loop, name="dashboard-bus", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        self._stop.set()
        self._jobs.put(None)
        for t in self._threads:
            t.join(3.0)
        for s in self.subs.values():
            s.close()


__all__ = ["Dashboard", "Finding", "Panels"]
