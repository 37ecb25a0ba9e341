"""The HIL dashboard: a viser web app over the Zenoh telemetry and calibration planes.

* 3D scene: road, the current manoeuvre's cones, lane boundaries and reference line
  (``plant_svc.core.manoeuvres``), the car body with four wheels showing their actual steer angle and
  spin, the trajectory trail and the driver's preview point.
* Live plots (uPlot), a 10 s rolling window pushed at up to ``frame_hz`` (25 Hz) and decimated (DESIGN.md §4:
  the server keeps only the latest update per element per 1/60 s). Units on the axes; the controller's
  non-NORMAL cycles shaded (its references, 0 then, are not drawn); Pause freezes the plots and a slider scrubs
  the whole run's history (``DashboardModel.history``); "Whole run" shows all of it.
* The push rate adapts to the slowest page (``probe_pages``: a localStorage read answered from the page's render
  loop times how far behind it is; ``dashboard.model.AdaptiveRate``), shown as "page lag" and "push" in the banner.
* A status banner of fixed height over the tabs (they never move): what is wrong now, where counters count the
  last 10 s (``dashboard.model.RECENT_S``), so a finding clears when its condition does. The Status tab: per
  service, every counter over the last 10 s and since start, and the loop's figures.
* Run control over ``hil/plant/run``: speed and mu checked against the plant's ranges before sending (a refusal
  says why; nothing is clamped); the reply says the plant's mode after the request; how the last run ended
  (passed, failed, timed out, stopped) is judged from the plant's own state, beside the plant's run event.
* Calibration over ``hil/controller/calib/**``: one text input per parameter in display units (degrees for
  angles, the store stays SI), invalid text and read-only parameters refused with the field restored; a
  parameter table (symbol, name, unit, working, reference, range, default, changed marker) grouped by block,
  with search and a diff view.
* Record panel over ``hil/recorder/control`` and ``hil/recorder/status``: start, stop, marker with a comment,
  and what the recorder writes (file, size, duration, messages, drops, error), or "no recorder".
* Replay mode: while a ``hil replay --to dashboard`` publishes ``hil/replay/status``, a red "REPLAY — <file>"
  banner heads the panel, the same stays fixed at the top of the window over the 3D view, a "REPLAY" label
  rides above the car and the status line says "not live", so nothing replayed passes for live; a timeline
  (dragging seeks), Play/Pause and a speed choice drive ``hil/replay/control``. The marker goes when the
  status stops coming (``dashboard.model.REPLAY_FRESH_S``).

Threads: Zenoh callbacks only queue bytes (``TelemetrySubscriber``); one render thread drains, decodes
and pushes batched updates inside ``server.atomic()``; calibration and run requests run in viser's
callback threads or a worker, never on the render thread. Recorder and replay requests go to one control
worker thread (viser's callback returns at once); a drag on the timeline queues only its latest position.
Run requests go to that worker too (they wait for the plant's mode). The parameter rows and values are shared
by the calibration thread, refresh workers and viser's callbacks: behind ``_calib_lock``, iterated from copies.
A page-probe thread times the pages once a second and sets ``push_hz``.
"""

from __future__ import annotations

import html
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import PurePath

import numpy as np
import viser
import viser.uplot as vu
import zenoh

from controller_svc.calibration import CalibrationClient, CalibrationError, CalibrationTimeout
from dashboard.auth import DashboardAuth
from dashboard.model import (
    COUNTERS,
    MU_MAX,
    MU_MIN,
    PAGE_PROBE_S,
    PAGE_PROBE_TIMEOUT_S,
    PLOTS,
    READ_ONLY_PARAMS,
    RECENT_S,
    SPEED_MAX_KMH,
    TIMING_RECENT_S,
    AdaptiveRate,
    Ch,
    DashboardModel,
    Finding,
    PageLag,
    ParamTableRow,
    TimingHistory,
    assess,
    display_unit,
    fmt_bytes,
    fmt_clock,
    fmt_param,
    param_symbol,
    param_table_rows,
    parse_param_text,
    parse_run_inputs,
    same_value,
)
from hil.core.types import PlantMode, Strategy, Wheel
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.publisher import TelemetrySubscriber
from hil.telemetry.run import RunClient
from hil.telemetry.topics import (
    CONTROLLER_STATE,
    EVENTS,
    HEALTH,
    PLANT_STATE,
    RECORDER_CONTROL,
    RECORDER_STATUS,
    REPLAY_CONTROL,
    REPLAY_STATUS,
)
from hil.timing import HIST_EDGES_US
from plant_svc.core.manoeuvres import SCENARIOS, Course, get_scenario
from plant_svc.core.params import VehicleParams

log = logging.getLogger(__name__)

COLOURS = {"ok": "#2b8a3e", "warn": "#e67700", "error": "#c92a2a"}
DEGRADED_FILL = "rgba(201,42,42,0.18)"
PLOT_HZ = 10.0  # live plot pushes per second at most (a person reads a chart at far less)
PLOT_INFO_S = 1.0  # the plot view's line ("live, 12.0 s … 22.0 s"), while live: this often
SLOW_PERIOD_S = 0.2  # status, trail, replay, recorder, timing: at most 5 Hz whatever the push rate
LINE_EM = 1.4
BANNER_LINES = 3  # findings the status banner shows; its height is fixed for them
_ONE_LINE = "white-space:nowrap;overflow:hidden;text-overflow:ellipsis"
REPLAY_COLOUR = "#c2255c"
REPLAY_SPEEDS = ("0.25", "0.5", "1", "2", "5", "10")
SEEK_HOLD_S = 1.5  # after a drag on the timeline (a speed choice), the replay's status leaves it alone this long
WHEEL_RADIUS_M = 0.33
WHEEL_WIDTH_M = 0.24


def _quat_z(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def _quat_x(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0)


def _quat_y(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0)


def _cone_mesh(radius: float = 0.15, height: float = 0.5, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    verts = np.vstack([np.c_[radius * np.cos(ang), radius * np.sin(ang), np.zeros(n)], [[0, 0, height]],
                       [[0, 0, 0]]]).astype(np.float32)
    apex, base = n, n + 1
    faces = [(i, (i + 1) % n, apex) for i in range(n)] + [((i + 1) % n, i, base) for i in range(n)]
    return verts, np.array(faces, dtype=np.uint32)


@dataclass
class ParamRow:
    info: p.ParamInfo
    handle: object  # viser GuiNumberHandle


class Dashboard:
    """Build the GUI on ``server`` and keep it fed from ``session``. ``start()`` runs the render thread."""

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
    ) -> None:
        """``token``: the shared token; with one, only pages that entered it may change anything (dashboard.auth)."""
        self.server = server
        self.auth = DashboardAuth(server, token)
        self.session = session
        self.frame_hz = frame_hz  # the highest push rate; push_hz follows the pages (adaptive_rate)
        self.adaptive_rate = adaptive_rate
        self.push_hz = frame_hz
        self.rate = AdaptiveRate(frame_hz)
        self.page_lag = PageLag()
        self._probe_thread: threading.Thread | None = None
        self._last_slow_s = -math.inf
        self.window_s = window_s
        self.plot_stride = max(1, int(window_s * 100 / plot_points))
        self.plot_hz = plot_hz  # live plots: at most this often, and only when a new sample came
        self._plot_next_s = -math.inf
        self._plot_last_t: float | None = None
        self._plot_info_mode, self._plot_info_next_s = "", -math.inf
        self.light_scene = light_scene
        self.model = DashboardModel(window_s=window_s)
        self.vehicle = VehicleParams()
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
        self.control_timeout_s = control_timeout_s
        self.run_settle_s = run_settle_s
        self.last_run_reply = ""
        self._run_seq = 0
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._control_thread: threading.Thread | None = None
        self._seek_lock = threading.Lock()
        self._seek_target: float | None = None  # latest timeline position asked for, not yet sent
        self._seek_touched = -math.inf           # time.monotonic() of the last drag on the timeline
        self._speed_touched = -math.inf          # ... and of the last speed choice
        self._replay_shown: str | None = None    # the file the replay marker shows (None: hidden)
        self.last_recorder_reply: p.RecorderReply | None = None
        self.last_replay_reply: p.ReplayReply | None = None
        self.frames = 0
        self.plot_updates = 0
        self.params: dict[str, ParamRow] = {}
        self._working: dict[str, float | int] = {}
        self._reference: dict[str, float | int] = {}
        self._param_version: int | None = None
        self._calib_lock = threading.RLock()  # self.params, _working, _reference, _infos: calib vs GUI threads
        self._infos: list[p.ParamInfo] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._calib_thread: threading.Thread | None = None
        self._course_name: str | None = None
        self._lanes = None
        self.last_calib_error: str | None = None

        server.scene.set_up_direction("+z")
        if light_scene:
            # Per-pixel work is what a software-rendered page (Debian chromium's SwiftShader) cannot keep up with:
            # shadow maps, image-based lighting from the environment map and the grid's shader each cost more than
            # the rest of the scene (benchmarks/bench_live_dashboard.py). Plain lights and line marks instead.
            server.scene.configure_default_lights(enabled=True, cast_shadow=False)
            server.scene.configure_environment_map(None)
        self._build_gui(scenario)
        self._build_scene()
        self._draw_course(get_scenario(scenario).course, scenario)

    # === GUI construction ============================================================================
    def _build_gui(self, scenario: str) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self._build_replay()
        self.status_html = gui.add_html(self._status_banner_html(time.monotonic_ns()))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Plots"):
            self._build_plots()
        with tabs.add_tab("Status"):
            self.health_html = gui.add_html("<i>no health yet</i>")
            self.events_html = gui.add_html("")
        with tabs.add_tab("Timing"):
            self._build_timing()
        with tabs.add_tab("Run"):
            self._build_run(scenario)
        with tabs.add_tab("Calibration"):
            self._build_calibration()
        with tabs.add_tab("Record"):
            self._build_record()
        self.tabs = tabs
        self.follow = gui.add_checkbox("Camera follows the car", True)

    def _build_plots(self) -> None:
        """Seven live plots with their units on the axes and the controller's non-NORMAL cycles shaded; Pause
        freezes them and lets the slider scrub the whole run's history (10 s windows), or shows the whole run."""
        gui = self.server.gui
        self.plot_pause = gui.add_checkbox("Pause plots", False, hint="freeze the plots; scrub the run below")
        self.plot_whole = gui.add_checkbox("Whole run", False, hint="the whole run so far instead of the last "
                                                                     f"{self.window_s:g} s")
        self.plot_scrub = gui.add_slider("Window end [s]", min=0.0, max=1.0, step=0.1, initial_value=0.0,
                                         visible=False, hint=f"the {self.window_s:g} s shown end here (plant time)")
        self.plot_info = gui.add_html(self._plot_info_html("live", None, None, 0))
        self._plot_dirty = False
        self._plot_x_range: tuple[float, float] | None = None
        self.plots = {}
        empty = np.zeros(0)
        for spec in PLOTS:
            series = [vu.Series(label="t [s]")] + [
                vu.Series(label=f"{label} [{spec.unit}]", stroke=colour, width=1.5)
                for _, label, colour in spec.channels
            ] + [vu.Series(label="not NORMAL", scale="mode", stroke="rgba(0,0,0,0)", width=0,
                           fill=DEGRADED_FILL)]
            self.plots[spec.key] = gui.add_uplot(
                data=tuple(empty for _ in series), series=tuple(series), title=spec.title,
                scales={"x": vu.Scale(time=False, auto=True), "mode": vu.Scale(auto=False, range=(0.0, 1.0))},
                axes=(vu.Axis(label="plant time t [s]"), vu.Axis(label=f"{spec.key} [{spec.unit}]")),
                aspect=2.2,
            )

        @self.plot_pause.on_update
        def _(_event) -> None:
            paused = bool(self.plot_pause.value)
            span = self.model.history_span()
            if paused and span is not None:
                self.plot_scrub.min = round(span[0], 1)
                self.plot_scrub.max = max(round(span[1], 1), round(span[0], 1) + 0.1)
                self.plot_scrub.value = self.plot_scrub.max
            self.plot_scrub.visible = paused
            self._plot_dirty = True

        @self.plot_scrub.on_update
        def _(_event) -> None:
            self._plot_dirty = True

        @self.plot_whole.on_update
        def _(_event) -> None:
            self._plot_dirty = True

    @staticmethod
    def _plot_info_html(mode: str, t0: float | None, t1: float | None, points: int) -> str:
        where = "" if t0 is None else f"{t0:.1f} s … {t1:.1f} s"
        text = {"live": "live", "paused": "paused", "whole": "whole run"}[mode]
        attrs = "" if t0 is None else f' data-t0="{t0:.1f}" data-t1="{t1:.1f}"'
        return (f'<div id="hil-plot-view" data-mode="{mode}" data-points="{points}"{attrs} style="font-size:0.8em;'
                f'color:#555">{text}{" · " + where if where else ""} · shaded: controller not NORMAL '
                "(references not drawn)</div>")

    def _build_timing(self) -> None:
        gui = self.server.gui
        self.timing_html = gui.add_html("<i>no timing yet: the plant reports it once a second in real time</i>")
        series = (vu.Series(label="t [s]"),
                  vu.Series(label="latency p50 [ms]", stroke="#1f77b4", width=1.5),
                  vu.Series(label="latency p99 [ms]", stroke="#1f77b4", width=1.5, dash=(6, 3)),
                  vu.Series(label="lateness p50 [ms]", stroke="#d62728", width=1.5),
                  vu.Series(label="lateness p99 [ms]", stroke="#d62728", width=1.5, dash=(6, 3)))
        self.timing_plot = gui.add_uplot(
            data=tuple(np.zeros(0) for _ in series), series=series,
            title="plant: end-to-end latency and wake-up lateness per 1 s window (t: s before now)",
            scales={"x": vu.Scale(time=False, auto=True)}, aspect=2.2)

    def _update_timing(self) -> None:
        plant = self.model.timing.get("plant")
        if plant is None or plant.last is None:
            return
        h = plant.last
        parts = ['<div id="hil-timing" style="font-size:0.75em">']
        for kind, title in (("latency", "End-to-end latency: sensor frames out → the controller's answer in"),
                            ("lateness", "Wake-up lateness of the plant's 10 ms cycle")):
            p50 = h.latency_us if kind == "latency" else h.lateness_p50_us
            p99 = h.latency_p99_us if kind == "latency" else h.lateness_p99_us
            parts.append(_hist_html(kind, title, plant, p50, p99))
        ctrl = self.model.health.get("controller")
        if ctrl is not None:
            c = ctrl[0]
            parts.append(f'<div id="hil-timing-controller">controller since start: {c.degraded_cycles} degraded, '
                         f"{c.held_cycles} held, {c.deadline_cycles} deadline, {c.overruns} overrun cycles</div>")
        parts.append("</div>")
        self.timing_html.content = "".join(parts)
        rows = np.array(plant.series, dtype=np.float64)
        if len(rows) >= 2:
            t = rows[:, 0] - rows[-1, 0]
            self.timing_plot.data = (t, *(rows[:, i] / 1000 for i in range(1, 5)))

    def _build_run(self, scenario: str) -> None:
        gui = self.server.gui
        sc = get_scenario(scenario)
        self.run_manoeuvre = gui.add_dropdown("Manoeuvre", tuple(sorted(SCENARIOS)), initial_value=scenario)
        # No min/max on the numbers: the browser would clamp silently. send_run checks the plant's ranges
        # (hil.telemetry.run.check_run_request) and says what it refused.
        self.run_speed = gui.add_number("Entry speed [km/h]", round(sc.entry_speed_mps * 3.6, 1), step=1.0,
                                        hint=f"accepted: (0, {SPEED_MAX_KMH:g}] km/h")
        self.run_mu = gui.add_number("Road mu [-]", sc.mu, step=0.05, hint=f"accepted: [{MU_MIN:g}, {MU_MAX:g}]")
        self.run_strategy = gui.add_dropdown("Strategy", tuple(s.name for s in Strategy),
                                             initial_value=Strategy.PROPOSED.name)
        buttons = gui.add_button_group("Run", ("Start", "Stop", "Reset"))
        self.run_reply = gui.add_html("")
        self.run_outcome_html = gui.add_html(self._run_outcome_html())

        @self.run_manoeuvre.on_update
        def _(_event) -> None:
            if _event.client is not None and not self.auth.is_authorised(_event.client.client_id):
                return  # the guard below puts the manoeuvre back
            s = get_scenario(self.run_manoeuvre.value)
            self.run_speed.value = round(s.entry_speed_mps * 3.6, 1)
            self.run_mu.value = s.mu

        def run(_event) -> None:
            action, fields = buttons.value, self._run_fields()
            self._submit(lambda: self.send_run(action, fields))

        buttons.on_click(self.auth.acting(lambda _e: f"run {buttons.value}", run))

        self.auth.guard(self.run_manoeuvre, self.run_speed, self.run_mu, self.run_strategy)

    def _run_outcome_html(self) -> str:
        """How the last run ended, judged from the plant's own state, and the plant's last run event."""
        out = self.model.run_outcome
        ev = self.model.run_event
        if out is None:
            text, kind, colour = "no run seen yet", "none", "#555"
        else:
            kind = out.kind
            colour = {"finished": COLOURS["ok"], "running": "#333", "stopped": COLOURS["warn"],
                      "timed_out": COLOURS["error"], "failed": COLOURS["error"]}[kind]
            text = ("Run " if kind == "running" else "Last run: ") + out.text
        said = (f'<div data-event="{html.escape(ev.code)}" style="color:#555">plant: '
                f"{html.escape(ev.message)}</div>") if ev is not None else ""
        return (f'<div id="hil-run-outcome" data-kind="{kind}" style="font-size:0.85em">'
                f'<div style="color:{colour};font-weight:bold">{html.escape(text)}</div>{said}</div>')

    def _build_replay(self) -> None:
        """The replay marker and timeline, hidden until a replay's status arrives."""
        gui = self.server.gui
        self.replay_banner = gui.add_html("", visible=False)
        self.replay_folder = gui.add_folder("Replay", visible=False)
        with self.replay_folder:
            self.replay_timeline = gui.add_slider("Position [s]", min=0.0, max=1.0, step=0.1, initial_value=0.0,
                                                  hint="drag to seek in the recording")
            self.replay_buttons = gui.add_button_group("Playback", ("Play", "Pause"))
            self.replay_speed = gui.add_dropdown("Speed [x]", REPLAY_SPEEDS, initial_value="1")
            self.replay_reply = gui.add_html("")

        @self.replay_timeline.on_update
        def _(event) -> None:
            if event.client is None:  # the dashboard itself moved it to the replay's position
                return
            if not self.auth.allowed(event, "replay seek"):
                return
            self.seek_replay(float(self.replay_timeline.value))

        @self.replay_buttons.on_click
        def _(_event) -> None:
            if not self.auth.allowed(_event, f"replay {self.replay_buttons.value}"):
                return
            action = p.ReplayAction.RESUME if self.replay_buttons.value == "Play" else p.ReplayAction.PAUSE
            self._submit(lambda: self.replay_control(action))

        @self.replay_speed.on_update
        def _(event) -> None:
            if event.client is None or not self.auth.allowed(event, "replay speed"):
                return
            speed = float(self.replay_speed.value)
            with self._seek_lock:
                self._speed_touched = time.monotonic()
            self._submit(lambda: self.replay_control(p.ReplayAction.SPEED, speed=speed))

    def _build_record(self) -> None:
        gui = self.server.gui
        self.rec_status = gui.add_html(self._recorder_html(None))
        self.rec_start = gui.add_button("Start recording", color="red")
        self.rec_stop = gui.add_button("Stop recording")
        self.rec_comment = gui.add_text("Marker comment", "")
        self.rec_marker = gui.add_button("Marker")
        self.rec_reply = gui.add_html("")
        self.rec_start.on_click(lambda e: self.auth.allowed(e, "Start recording")
                                and self._submit(lambda: self.recorder_control(p.RecorderAction.START)))
        self.rec_stop.on_click(lambda e: self.auth.allowed(e, "Stop recording")
                               and self._submit(lambda: self.recorder_control(p.RecorderAction.STOP)))
        self.auth.guard(self.rec_comment)

        def marker(_event) -> None:
            comment = str(self.rec_comment.value)
            self._submit(lambda: self.recorder_control(p.RecorderAction.MARKER, comment))

        self.rec_marker.on_click(self.auth.acting("Marker", marker))

    def _build_calibration(self) -> None:
        gui = self.server.gui
        self.calib_status = gui.add_html("<i>connecting to the controller...</i>")
        with gui.add_folder("Actions"):
            self.calib_apply = gui.add_button("Apply changes", color="green")
            self.calib_revert = gui.add_button("Revert all to reference")
            self.calib_to_ref = gui.add_button("Copy working to reference")
            self.calib_path = gui.add_text("Parameter file", "hil-params.json")
            self.calib_save = gui.add_button("Save set")
            self.calib_load = gui.add_button("Load set")
        acting = self.auth.acting

        def apply(_event) -> None:
            texts = self._param_texts()
            self._submit(lambda: self.apply_changes(texts))

        def on_file(what: str, call):
            def act(_event) -> None:
                path = str(self.calib_path.value)
                self._submit(lambda: self._calib_action(what, lambda: call(path)))
            return act

        self.calib_apply.on_click(acting("Apply changes", apply))
        self.calib_revert.on_click(acting("Revert all", lambda _e: self._submit(
            lambda: self._calib_action("revert", lambda: self.calib.revert()))))
        self.calib_to_ref.on_click(acting("Copy working to reference", lambda _e: self._submit(
            lambda: self._calib_action("copy working to reference", self.calib.copy_working_to_reference))))
        self.calib_save.on_click(acting("Save set", on_file("save", lambda path: self.calib.save(path))))
        self.calib_load.on_click(acting("Load set", on_file("load", lambda path: self.calib.load(path))))
        self.auth.guard(self.calib_path)
        with gui.add_folder("Parameter table"):
            self.calib_search = gui.add_text("Search parameters", "", hint="name, readable name or symbol")
            self.calib_diff = gui.add_checkbox("Only changed vs reference (diff)", False)
            self.calib_table = gui.add_html("<i>no parameters yet</i>")
        self.calib_search.on_update(lambda _e: self._render_param_table())
        self.calib_diff.on_update(lambda _e: self._render_param_table())
        self._param_container = gui.add_folder("Parameters (working page)")

    def _build_param_inputs(self, listing: p.CalibListReply) -> None:
        """One text input per parameter, by block, in display units (degrees for angles). Text, not a number
        widget: the browser neither clamps nor swallows what was typed; apply_changes checks it and the
        controller checks the range, and a refused field is put back to the running value where it is seen."""
        gui = self.server.gui
        folders: dict[str, object] = {}
        with self._calib_lock, self.server.atomic(), self._param_container:
            self._infos = list(listing.params)
            for info in listing.params:
                if info.name in self.params:
                    continue
                if info.block not in folders:
                    folders[info.block] = gui.add_folder(info.block, expand_by_default=False)
                with folders[info.block]:
                    unit = display_unit(info.unit)[0]
                    fixed = READ_ONLY_PARAMS.get(info.name, "")
                    handle = gui.add_text(
                        self._label(info, info.working, info.reference), fmt_param(info.working, info.unit, info.type),
                        disabled=bool(fixed),
                        hint=(f"{info.name} [{unit}], range [{fmt_param(info.min, info.unit, info.type)}, "
                              f"{fmt_param(info.max, info.unit, info.type)}], step "
                              f"{fmt_param(info.step, info.unit, info.type)}, default "
                              f"{fmt_param(info.default, info.unit, info.type)}: {info.description}"
                              + (f" (read-only: {fixed})" if fixed else "")))
                self.params[info.name] = ParamRow(info=info, handle=handle)
                self.auth.guard(handle)

    @staticmethod
    def _label(info: p.ParamInfo, working: float | int, reference: float | int) -> str:
        marker = "● " if not same_value(working, reference) else ""
        sym, readable = param_symbol(info.name)
        lock = " 🔒" if info.name in READ_ONLY_PARAMS else ""
        return f"{marker}{sym} {readable} [{display_unit(info.unit)[0]}]{lock}"

    def _render_param_table(self) -> None:
        with self._calib_lock:
            if not self._infos:
                return
            rows = param_table_rows(self._infos, self._working, self._reference,
                                    search=str(self.calib_search.value), only_changed=bool(self.calib_diff.value))
            total, changed = len(self._infos), sum(1 for i in self._infos if not same_value(
                self._working.get(i.name, i.working), self._reference.get(i.name, i.reference)))
            # Under the lock: two threads rendering must not push an older table after a newer one.
            self.calib_table.content = _param_table_html(rows, total=total, changed=changed,
                                                         diff=bool(self.calib_diff.value))

    # === scene =======================================================================================
    def _build_scene(self) -> None:
        sc = self.server.scene
        v = self.vehicle
        sc.add_light_hemisphere("/light")
        self.car = sc.add_frame("/car", show_axes=False)
        body_len, body_w = v.body_length_m, v.body_width_m
        body_cx = v.cg_to_front_bumper_m - body_len / 2
        self.body = sc.add_frame("/car/body_frame", show_axes=False)
        sc.add_box("/car/body_frame/body", color=(40, 110, 200), dimensions=(body_len, body_w, 0.55),
                   position=(body_cx, 0.0, 0.62), opacity=0.85)
        sc.add_box("/car/body_frame/cabin", color=(30, 60, 110), dimensions=(2.2, body_w * 0.9, 0.45),
                   position=(body_cx - 0.3, 0.0, 1.1))
        a, b = v.cg_to_front_axle_m, v.cg_to_rear_axle_m
        tf, tr = v.track_front_m, v.track_rear_m
        pos = {Wheel.FL: (a, tf / 2), Wheel.FR: (a, -tf / 2), Wheel.RL: (-b, tr / 2), Wheel.RR: (-b, -tr / 2)}
        self.wheel_frames = []
        self.hub_frames = []
        for w in Wheel:
            x, y = pos[w]
            wf = sc.add_frame(f"/car/wheel_{w.name}", show_axes=False, position=(x, y, WHEEL_RADIUS_M))
            hub = sc.add_frame(f"/car/wheel_{w.name}/hub", show_axes=False)
            sc.add_cylinder(f"/car/wheel_{w.name}/hub/tyre", radius=WHEEL_RADIUS_M, height=WHEEL_WIDTH_M,
                            color=(25, 25, 25), wxyz=_quat_x(math.pi / 2))
            sc.add_box(f"/car/wheel_{w.name}/hub/spoke", color=(230, 230, 230),
                       dimensions=(2 * WHEEL_RADIUS_M * 0.9, WHEEL_WIDTH_M + 0.02, 0.07))
            self.wheel_frames.append(wf)
            self.hub_frames.append(hub)
        self.preview = sc.add_icosphere("/preview", radius=0.25, color=(255, 200, 0), position=(0, 0, 0.3))
        # At the scene root, moved with the car each frame (a label under /car lags the car's transform).
        self.replay_label = sc.add_label("/replay_label", "REPLAY", position=(0.0, 0.0, 2.5), visible=False,
                                         font_screen_scale=1.6, anchor="bottom-center")
        self.trail = None
        self._spin = [0.0] * 4
        self._last_spin_t: float | None = None

    def _draw_course(self, course: Course, name: str) -> None:
        sc = self.server.scene
        end = course.end_x_m if math.isfinite(course.end_x_m) else 300.0
        x0, x1 = -course.approach_m - 20.0, end + 40.0
        with self.server.atomic():
            sc.add_box("/course/road", color=(120, 120, 120), dimensions=(x1 - x0, 16.0, 0.02),
                       position=((x0 + x1) / 2, 0.0, -0.012))
            if self.light_scene:  # a mark across the road every 5 m: the motion cue of the grid, as lines
                marks = [((x, -8.0, 0.005), (x, 8.0, 0.005)) for x in np.arange(math.ceil(x0 / 5) * 5, x1, 5.0)]
                sc.add_line_segments("/course/grid", np.array(marks, dtype=np.float32), (200, 200, 200),
                                     thickness=0.03)
            else:
                sc.add_grid("/course/grid", width=x1 - x0, height=40.0, plane="xy",
                            position=((x0 + x1) / 2, 0.0, -0.001), cell_size=1.0, section_size=10.0)
            xs = np.arange(x0, x1, 0.5)
            ys = np.array([course.y_ref(x) for x in xs])
            pts = np.c_[xs, ys, np.full_like(xs, 0.01)]
            segs = np.stack([pts[:-1], pts[1:]], axis=1).astype(np.float32)
            sc.add_line_segments("/course/reference", segs, (255, 255, 255), thickness=0.05)
            lane_segs = []
            for lane in course.lanes:
                for y in (lane.y_right_m, lane.y_left_m):
                    lane_segs.append(((lane.x0_m, y, 0.02), (lane.x1_m, y, 0.02)))
            if self._lanes is not None:
                self._lanes.remove()
                self._lanes = None
            if lane_segs:
                self._lanes = sc.add_line_segments("/course/lanes", np.array(lane_segs, dtype=np.float32),
                                                   (255, 140, 0), thickness=0.08)
            verts, faces = _cone_mesh()
            if course.cones:
                cones = np.array([(x, y, 0.0) for x, y in course.cones], dtype=np.float32)
                sc.add_batched_meshes_simple("/course/cones", verts, faces,
                                             batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(cones), 1)),
                                             batched_positions=cones, batched_colors=(255, 100, 0))
            else:
                sc.add_batched_meshes_simple("/course/cones", verts, faces, batched_wxyzs=np.zeros((0, 4)),
                                             batched_positions=np.zeros((0, 3)), batched_colors=(255, 100, 0))
        self._course_name = name

    def _update_scene(self, st: p.PlantState) -> None:
        self.car.position = (st.x_m, st.y_m, 0.0)
        self.car.wxyz = _quat_z(st.psi_rad)
        self.body.wxyz = _quat_x(st.roll_rad)
        t = st.t_ns / 1e9
        dt = 0.0 if self._last_spin_t is None or t < self._last_spin_t else t - self._last_spin_t
        self._last_spin_t = t
        for i, w in enumerate(Wheel):
            self.wheel_frames[i].wxyz = _quat_z(st.steer_actual_rad[w])
            # Cap the displayed rotation per frame below half a turn so the spin stays readable.
            self._spin[i] = (self._spin[i] + max(-2.5, min(2.5, st.wheel_speed_radps[w] * dt))) % (2 * math.pi)
            self.hub_frames[i].wxyz = _quat_y(self._spin[i])
        self.preview.position = (st.preview_x_m, st.preview_y_m, 0.3)
        if self._replay_shown is not None:
            self.replay_label.position = (st.x_m, st.y_m, 2.5)

    def _update_trail(self) -> None:
        pts = self.model.trail
        if len(pts) < 2:
            return
        arr = np.array(pts, dtype=np.float32)
        arr = np.c_[arr, np.full(len(arr), 0.03, dtype=np.float32)]
        segs = np.stack([arr[:-1], arr[1:]], axis=1)
        if self.trail is None:
            self.trail = self.server.scene.add_line_segments("/trail", segs, (220, 30, 30), thickness=0.1)
        else:
            self.trail.points = segs

    def _follow_camera(self, st: p.PlantState) -> None:
        if not self.follow.value:
            return
        c, s = math.cos(st.psi_rad), math.sin(st.psi_rad)
        for client in self.server.get_clients().values():
            client.camera.look_at = (st.x_m + 6 * c, st.y_m + 6 * s, 0.5)
            client.camera.position = (st.x_m - 14 * c + 6 * s, st.y_m - 14 * s - 6 * c, 7.0)

    # === plots and status ============================================================================
    def _update_plots(self) -> None:
        """Live: the rolling window, every frame. Paused: nothing new, except when the slider or the view
        changed (then the history's window at the slider). Whole run: the history, decimated."""
        paused, whole = bool(self.plot_pause.value), bool(self.plot_whole.value)
        now_s = time.monotonic()
        points = self.window_s * 100 / self.plot_stride
        if paused or whole:
            if paused and not self._plot_dirty:
                return
            self._plot_dirty = False
            span = self.model.history_span()
            if span is None:
                return
            if whole:
                end = float(self.plot_scrub.value) if paused else span[1]
                t, data = self.model.window_at(end, end - span[0], int(points * 4))
            else:
                t, data = self.model.window_at(float(self.plot_scrub.value), self.window_s, int(points))
            mode = "paused" if paused else "whole"
        else:
            # Seven charts of a few hundred points, redrawn on every push, cost a software-rendered page more than
            # the scene: live plots go at plot_hz, and not at all while no new sample came (a stopped loop).
            newest = self.model.newest_t()
            # Half a frame early still counts: frames come on a fixed grid, and a frame a little late must not
            # push every later one past the mark (live plots at half of plot_hz when push_hz equals it). The first
            # frame after a pause always draws: a run that ended meanwhile brings no new sample, and the view
            # would stay paused.
            if self._plot_info_mode == "live" and (now_s + 0.5 / self.push_hz < self._plot_next_s
                                                   or newest == self._plot_last_t):
                return
            self._plot_next_s = now_s + 1.0 / self.plot_hz
            self._plot_last_t = newest
            t, data = self.model.window(self.plot_stride)
            mode = "live"
        if len(t) < 2:
            return
        # The view's line: at once when the mode changes, then about once a second while live. (It went by the
        # frame count once, and a plot updating only on odd frames never said "live" again after a pause.)
        if mode != "live" or mode != self._plot_info_mode or now_s >= self._plot_info_next_s:
            self._plot_info_mode, self._plot_info_next_s = mode, now_s + PLOT_INFO_S
            info = self._plot_info_html(mode, float(t[0]), float(t[-1]), len(t))
            if info != self.plot_info.content:
                self.plot_info.content = info
        # viser's uPlot keeps the x bounds relative to the data across updates, which loses a jump back in time
        # (a scrub): a paused view pins its x range (a chart rebuild per scrub), a running one follows the data.
        x_range = (float(t[0]), float(t[-1])) if paused else None
        if x_range != self._plot_x_range:
            self._plot_x_range = x_range
            x_scale = (vu.Scale(time=False, auto=True) if x_range is None
                       else vu.Scale(time=False, auto=False, range=x_range))
            for h in self.plots.values():
                h.scales = {"x": x_scale, "mode": vu.Scale(auto=False, range=(0.0, 1.0))}
        for spec in PLOTS:
            cols = tuple(data[ch].astype(np.float64) for ch, _, _ in spec.channels)
            self.plots[spec.key].data = (t.astype(np.float64), *cols, data[Ch.DEGRADED].astype(np.float64))
        self.plot_updates += 1

    def _update_status(self) -> None:
        now = time.monotonic_ns()
        self.status_html.content = self._status_banner_html(now)
        if self.model.health:
            self.health_html.content = self._health_html(now)
        if self.model.events:
            ev = list(self.model.events)[-8:][::-1]
            self.events_html.content = "<div style='font-size:0.75em'>" + "".join(
                f"<div style='color:{_sev_colour(e.severity)}'>[{e.service}] {e.severity.name}: "
                f"{html.escape(e.message)}</div>" for e in ev) + "</div>"

    def _status_banner_html(self, now: int) -> str:
        """The banner over the tabs: a fixed height whatever it says (the tabs never move when warnings come
        and go); the worst BANNER_LINES findings, then where the run is."""
        findings = assess(self.model, now)
        st, ctrl = self.model.plant, self.model.ctrl
        if not findings and st is None and not self.model.health:
            worst, head = "waiting", f'<div style="color:#555;{_ONE_LINE}">waiting for telemetry...</div>'
        elif findings:
            worst = findings[0].level
            # BANNER_LINES lines in all: when more are wrong, the last line says how many more.
            shown = findings if len(findings) <= BANNER_LINES else findings[:BANNER_LINES - 1]
            more = len(findings) - len(shown)
            head = "".join(f'<div class="hil-finding" data-level="{f.level}" style="color:{COLOURS[f.level]};'
                           f'{_ONE_LINE}">⚠ {html.escape(f.what)}</div>' for f in shown)
            if more:
                head += f'<div style="color:#555;{_ONE_LINE}">… and {more} more on the Status tab</div>'
        else:
            worst, head = "ok", f'<div style="color:{COLOURS["ok"]};{_ONE_LINE}">● all nominal</div>'
        parts = []
        rp = self.model.replay(now)
        if rp is not None:
            parts.append(f'<b style="color:{REPLAY_COLOUR}">REPLAY of {html.escape(PurePath(rp.path).name)}: '
                         "not live</b>")
        if st is not None:
            parts.append(f"{html.escape(st.scenario or st.manoeuvre.name)} · {st.plant_mode.name} · "
                         f"v {st.v_x_mps * 3.6:.0f} km/h · progress {st.progress * 100:.0f} % · "
                         f"cones {st.cone_strikes}")
        if ctrl is not None:
            parts.append(f"controller {ctrl.mode.name} · {ctrl.strategy.name} · params v{ctrl.param_version}")
        lag50, lag95 = self.model.lag.percentile_ms(50), self.model.lag.percentile_ms(95)
        page = self.page_lag.slowest_s(now)
        page_text = "–" if page is None else f"{page * 1000:.0f} ms"
        parts.append(f"telemetry lag p50 {lag50:.1f} ms, p95 {lag95:.1f} ms · page lag {page_text} · "
                     f"push {self.push_hz:.1f} Hz")
        if len(parts) > 3:  # three lines: the replay note stays first, the last two share a line
            parts = [*parts[:2], " · ".join(parts[2:])]
        info = "".join(f'<div style="{_ONE_LINE}">{x}</div>' for x in parts)
        # For a test's (or a curious user's) look from the page: when this was pushed and when the newest plant
        # state in it was published, both in wall-clock ms (the page's Date.now()).
        wall_off_ns = time.time_ns() - now
        pub_ms = "" if st is None else f"{(st.timestamp_ns + wall_off_ns) / 1e6:.1f}"
        return (f'<div id="hil-status" data-level="{worst}" data-findings="{len(findings)}" '
                f'data-push-ms="{(now + wall_off_ns) / 1e6:.1f}" data-pub-ms="{pub_ms}" '
                f'data-page-lag-ms="{"" if page is None else f"{page * 1000:.0f}"}" '
                f'data-push-hz="{self.push_hz:.2f}" '
                f'style="border-left:6px solid {COLOURS.get(worst, "#adb5bd")};padding-left:6px;font-size:0.85em;'
                f'line-height:{LINE_EM}em;height:{(BANNER_LINES + 3) * LINE_EM:.2f}em;overflow:hidden;'
                f'box-sizing:content-box">'
                f'<div style="height:{BANNER_LINES * LINE_EM:.2f}em;overflow:hidden">{head}</div>'
                f'<div style="height:{3 * LINE_EM:.2f}em;overflow:hidden">{info}</div></div>')

    def _health_html(self, now: int) -> str:
        """Per service: the loop's figures of the last 1 s window, then every counter over the last 10 s and
        since start (health counts are cumulative since the service started; the 10 s deltas come from the
        model). Three narrow columns: the table fits the panel."""
        blocks = []
        for service, (h, rx) in sorted(self.model.health.items()):
            age = (now - rx) / 1e9
            counters = self.model.counters.get(service)
            rows = []
            for c in COUNTERS:
                recent = counters.recent(c.field, now) if counters else 0
                total = counters.total(c.field) if counters else 0
                colour = COLOURS[c.level] if (c.level and recent) else "inherit"
                rows.append(f'<tr data-counter="{c.field}" style="color:{colour}"><td>{html.escape(c.label)}</td>'
                            f'<td data-recent="{recent}" style="text-align:right">{recent}</td>'
                            f'<td data-total="{total}" style="text-align:right">{total}</td></tr>')
            loop = (f"period {h.period_mean_us / 1000:.2f} ms · jitter {h.period_jitter_us / 1000:.2f} ms · "
                    f"latency {_fmt(h.latency_us / 1000)} ms · bus {_fmt(h.bus_load_pct)} % · "
                    f"rx/tx {_fmt(h.frames_rx_per_s, 0)}/{_fmt(h.frames_tx_per_s, 0)} fps · "
                    f"health {age:.1f} s ago")
            blocks.append(
                f'<div class="hil-health" data-service="{html.escape(service)}" style="margin-bottom:0.5em">'
                f'<b>{html.escape(service)}</b> <span style="color:#555">(last {h.window_s:.0f} s window: '
                f'{loop})</span>'
                '<table style="width:100%;table-layout:fixed;border-collapse:collapse">'
                '<colgroup><col style="width:56%"><col style="width:22%"><col style="width:22%"></colgroup>'
                f'<tr><th style="text-align:left">counter</th><th style="text-align:right">last {RECENT_S:.0f} s</th>'
                '<th style="text-align:right">since start</th></tr>' + "".join(rows) + "</table></div>")
        return ('<div id="hil-health" style="font-size:0.75em;max-width:100%;overflow-wrap:anywhere">'
                + "".join(blocks) + "</div>")

    # === render loop =================================================================================
    def tick(self) -> None:
        """One frame: drain, ingest, push. Called by the render thread (or a test)."""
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
        st = m.plant
        with self.server.atomic():
            if st is not None:
                if st.scenario and st.scenario != self._course_name and st.scenario in SCENARIOS:
                    self._draw_course(get_scenario(st.scenario).course, st.scenario)
                self._update_scene(st)
                self._follow_camera(st)
            self._update_plots()
            now_s = time.monotonic()
            if now_s - self._last_slow_s >= SLOW_PERIOD_S:
                self._last_slow_s = now_s
                outcome = self._run_outcome_html()
                if outcome != self.run_outcome_html.content:
                    self.run_outcome_html.content = outcome
                self._update_trail()
                self._update_status()
                self._update_replay()
                self._update_recorder()
                self._update_timing()
        if m.ctrl is not None and m.ctrl.param_version != self._param_version and self.params:
            self._param_version = m.ctrl.param_version
            self._spawn(self.refresh_params)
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

    def _calib_loop(self) -> None:
        while not self._stop.is_set() and not self.params:
            try:
                listing = self.calib.list()
            except (CalibrationError, CalibrationTimeout) as exc:
                self.calib_status.content = (f"<span style='color:{COLOURS['warn']}'>no controller: "
                                             f"{html.escape(str(exc))}</span>")
                self._stop.wait(2.0)
                continue
            self._build_param_inputs(listing)
            self._apply_listing(listing)
            self._param_version = listing.version
            self.calib_status.content = f"<span style='color:{COLOURS['ok']}'>{len(listing.params)} parameters, " \
                                        f"version {listing.version}</span>"

    # === page-side lag (issue 12, point 6) ==========================================================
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

    def _spawn(self, fn) -> None:
        threading.Thread(target=fn, daemon=True).start()

    def start(self) -> Dashboard:
        self._thread = threading.Thread(target=self._render_loop, name="dashboard-render", daemon=True)
        self._thread.start()
        self._calib_thread = threading.Thread(target=self._calib_loop, name="dashboard-calib", daemon=True)
        self._calib_thread.start()
        self._control_thread = threading.Thread(target=self._control_loop, name="dashboard-control", daemon=True)
        self._control_thread.start()
        self._probe_thread = threading.Thread(target=self._probe_loop, name="dashboard-page-probe", daemon=True)
        self._probe_thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._jobs.put(None)
        for t in (self._thread, self._calib_thread, self._control_thread, self._probe_thread):
            if t is not None:
                t.join(3.0)
        for s in self.subs.values():
            s.close()

    # === calibration =================================================================================
    def _apply_listing(self, listing: p.CalibListReply) -> None:
        with self._calib_lock:
            new_w = {i.name: i.working for i in listing.params}
            new_r = {i.name: i.reference for i in listing.params}
            self._sync_inputs(new_w, new_r)

    def _sync_inputs(self, new_w: dict, new_r: dict) -> None:
        """Show new running values; keep values the user is editing (they differ from the old running value).
        Runs on the calibration thread and on refresh threads: the caller holds ``_calib_lock``, and the rows
        are iterated from a copy (a parameter list arriving meanwhile must not break the loop)."""
        with self._calib_lock, self.server.atomic():
            for name, row in list(self.params.items()):
                if name not in new_w:
                    continue
                info = row.info
                shown = fmt_param(new_w[name], info.unit, info.type)
                old = self._working.get(name)
                text = str(row.handle.value)
                editing = old is not None and text != fmt_param(old, info.unit, info.type)
                if not editing or text == shown:
                    row.handle.value = shown
                row.handle.label = self._label(info, new_w[name], new_r.get(name, new_w[name]))
            self._working, self._reference = dict(new_w), dict(new_r)
        self._render_param_table()

    def refresh_params(self) -> None:
        try:
            w = self.calib.get_many(page="working")
            r = self.calib.get_many(page="reference")
        except (CalibrationError, CalibrationTimeout) as exc:
            self._calib_error(f"refresh failed: {exc}")
            return
        with self._calib_lock:
            self._sync_inputs(dict(w.values), dict(r.values))

    def _param_texts(self) -> dict[str, str]:
        """What every parameter input shows now (no lock: it runs on viser's event loop, see auth.acting)."""
        return {name: str(row.handle.value) for name, row in list(self.params.items())}

    def _edits(self, texts: dict[str, str] | None = None) -> tuple[dict[str, float | int], dict[str, str]]:
        """(changes in SI, refusals by name) from what the inputs show (or ``texts`` showed) against the running
        values."""
        changes: dict[str, float | int] = {}
        refused: dict[str, str] = {}
        with self._calib_lock:
            for name, row in list(self.params.items()):
                info = row.info
                text = str(row.handle.value) if texts is None else texts.get(name)
                if text is None:
                    continue
                working = self._working.get(name)
                if working is None or text == fmt_param(working, info.unit, info.type):
                    continue
                value = parse_param_text(text, info)
                if isinstance(value, str):
                    refused[name] = value
                elif same_value(value, working):
                    continue
                elif name in READ_ONLY_PARAMS:
                    refused[name] = f"{name} is read-only: {READ_ONLY_PARAMS[name]}"
                else:
                    changes[name] = value
        return changes, refused

    def pending_changes(self) -> dict[str, float | int]:
        """The edited parameters that parse, in SI units (what Apply would send)."""
        return self._edits()[0]

    def _restore(self, names) -> None:
        with self._calib_lock, self.server.atomic():
            for n in names:
                row = self.params[n]
                if n in self._working:
                    row.handle.value = fmt_param(self._working[n], row.info.unit, row.info.type)

    def apply_changes(self, texts: dict[str, str] | None = None) -> p.CalibSetReply | None:
        """Send every edited parameter in one all-or-nothing ``set``; on refusal (text that is no number, a
        read-only parameter, the controller's range check) show the error and put the refused inputs back to
        the running values. ``texts``: the inputs as read when Apply was clicked (default: as they are now)."""
        changes, refused = self._edits(texts)
        if refused:
            self._restore(refused)
            self._calib_error("; ".join(refused.values()) + " (field restored to the running value; nothing sent)")
            return None
        if not changes:
            self._calib_ok("nothing to apply")
            return None
        try:
            reply = self.calib.set_many(changes)
        except (CalibrationError, CalibrationTimeout) as exc:
            self._calib_error(str(exc))
            self.refresh_params()
            self._restore(changes)
            return None
        self.refresh_params()
        shown = []
        for k, v in reply.applied.items():
            info = self.params[k].info
            shown.append(f"{k} = {fmt_param(v, info.unit, info.type)} {display_unit(info.unit)[0]}")
        self._calib_ok(f"applied {', '.join(shown)} (version {reply.version})")
        return reply

    def _calib_action(self, what: str, fn) -> None:
        try:
            reply = fn()
        except (CalibrationError, CalibrationTimeout, rpc.RemoteError) as exc:
            self._calib_error(f"{what}: {exc}")
            return
        self.refresh_params()
        extra = f" ({reply.path}, {reply.count} parameters)" if isinstance(reply, p.CalibFileReply) else ""
        self._calib_ok(f"{what} done{extra}, version {getattr(reply, 'version', '?')}")

    def _calib_ok(self, msg: str) -> None:
        self.last_calib_error = None
        self.calib_status.content = f"<div id='hil-calib-ok' style='color:{COLOURS['ok']}'>✔ {html.escape(msg)}</div>"

    def _calib_error(self, msg: str) -> None:
        self.last_calib_error = msg
        self.calib_status.content = (f"<div id='hil-calib-error' style='color:{COLOURS['error']};font-weight:bold'>"
                                     f"✖ refused: {html.escape(msg)}</div>")
        for client in self.server.get_clients().values():
            client.add_notification("Calibration refused", msg, color="red", auto_close_seconds=8.0)

    # === recorder and replay control ==================================================================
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

    def recorder_control(self, action: p.RecorderAction, comment: str = "") -> p.RecorderReply | None:
        """One request to the recorder; shows its reply (or that none answered) under the buttons."""
        what = {p.RecorderAction.START: "Start", p.RecorderAction.STOP: "Stop", p.RecorderAction.MARKER: "Marker",
                p.RecorderAction.STATUS: "Status"}[action]
        try:
            reply = rpc.call(self.session, RECORDER_CONTROL,
                             p.RecorderRequest(timestamp_ns=time.monotonic_ns(), action=action, comment=comment),
                             timeout_s=self.control_timeout_s)
        except rpc.RequestTimeout:
            self.rec_reply.content = (f"<div id='hil-recorder-reply' data-accepted='false' style='color:"
                                      f"{COLOURS['error']}'>{what}: no recorder answered (is `hil record` "
                                      "running?)</div>")
            return None
        except (rpc.RemoteError, p.PayloadError) as exc:
            self.rec_reply.content = (f"<div id='hil-recorder-reply' data-accepted='false' style='color:"
                                      f"{COLOURS['error']}'>{what} refused: {html.escape(str(exc))}</div>")
            return None
        self.last_recorder_reply = reply
        self.model.ingest_recorder(reply.status, time.monotonic_ns())
        if reply.accepted:
            text, colour = f"{what}: done" + (f" ({reply.reason})" if reply.reason else ""), COLOURS["ok"]
        else:
            text, colour = f"{what} refused: {reply.reason}", COLOURS["error"]
        self.rec_reply.content = (f"<div id='hil-recorder-reply' data-accepted='{str(reply.accepted).lower()}' "
                                  f"style='color:{colour}'>{html.escape(text)}</div>")
        self.rec_status.content = self._recorder_html(reply.status)
        return reply

    @staticmethod
    def _recorder_html(st: p.RecorderStatus | None) -> str:
        if st is None:
            return (f"<div id='hil-recorder' data-state='none' style='color:{COLOURS['warn']}'>no recorder "
                    "(start one with <code>hil record --paused</code>)</div>")
        name = html.escape(PurePath(st.path).name) if st.path else "–"
        state = "error" if st.error else "recording" if st.recording else "idle"
        head = (f"<b style='color:{COLOURS['error']}'>● REC</b> {name}" if st.recording
                else "<b>not recording</b>" + (f" · last file {name}" if st.path else ""))
        size = f"size {fmt_bytes(st.size_bytes)} · " if st.recording else ""  # a closed file reports 0
        rows = (f"{size}duration {fmt_clock(st.duration_s)} · {st.messages} messages · drops {st.dropped} · "
                f"files {st.files} · markers {st.markers}")
        err = (f"<div style='color:{COLOURS['error']};font-weight:bold'>✖ {html.escape(st.error)}</div>"
               if st.error else "")
        return (f"<div id='hil-recorder' data-state='{state}' data-file='{name}' style='font-size:0.85em'>"
                f"{head}<br>{rows}{err}</div>")

    def _update_recorder(self) -> None:
        self.rec_status.content = self._recorder_html(self.model.recorder(time.monotonic_ns()))

    def replay_control(self, action: p.ReplayAction, *, position_s: float = 0.0,
                       speed: float = 1.0) -> p.ReplayReply | None:
        try:
            reply = rpc.call(self.session, REPLAY_CONTROL,
                             p.ReplayRequest(timestamp_ns=time.monotonic_ns(), action=action, position_s=position_s,
                                             speed=speed), timeout_s=self.control_timeout_s)
        except (rpc.RequestTimeout, rpc.RemoteError, p.PayloadError) as exc:
            self.replay_reply.content = f"<span style='color:{COLOURS['error']}'>{html.escape(str(exc))}</span>"
            return None
        self.last_replay_reply = reply
        self.model.ingest_replay(reply.status, time.monotonic_ns())
        if reply.accepted and not reply.reason:
            self.replay_reply.content = ""
        else:
            colour = COLOURS["warn"] if reply.accepted else COLOURS["error"]
            text = reply.reason if reply.accepted else f"refused: {reply.reason}"
            self.replay_reply.content = f"<span style='color:{colour}'>{html.escape(text)}</span>"
        return reply

    def seek_replay(self, position_s: float) -> None:
        """Queue a seek; while the timeline is dragged only the latest position is sent."""
        with self._seek_lock:
            first = self._seek_target is None
            self._seek_target = position_s
            self._seek_touched = time.monotonic()
        if first:
            self._submit(self._send_seek)

    def _send_seek(self) -> None:
        with self._seek_lock:
            target, self._seek_target = self._seek_target, None
        if target is not None:
            self.replay_control(p.ReplayAction.SEEK, position_s=target)

    def _update_replay(self) -> None:
        rp = self.model.replay(time.monotonic_ns())
        if rp is None:
            if self._replay_shown is not None:
                self._replay_shown = None
                self.replay_banner.visible = False
                self.replay_folder.visible = False
                self.replay_label.visible = False
                self.replay_banner.content = ""
            return
        name = html.escape(PurePath(rp.path).name)
        state = "finished" if rp.finished else "paused" if rp.paused else f"playing {rp.speed:g}×"
        where = f"{fmt_clock(rp.position_s)} / {fmt_clock(rp.duration_s)} · {state}"
        # The panel's block, and the same over the 3D view, fixed at the top of the window.
        banner = (
            f'<div id="hil-replay" data-file="{name}" data-paused="{str(rp.paused).lower()}" '
            f'title="{html.escape(rp.path)}" style="background:{REPLAY_COLOUR};color:white;font-weight:bold;'
            f'padding:6px 8px;border-radius:4px">'
            f'<div style="font-size:1.15em">REPLAY — {name}</div>'
            f'<div style="font-weight:normal;font-size:0.85em">{where} · not live</div></div>'
            f'<div id="hil-replay-overlay" style="position:fixed;top:10px;left:50%;transform:translateX(-50%);'
            f"z-index:1000;background:{REPLAY_COLOUR};color:white;font-weight:bold;padding:6px 16px;"
            f'border-radius:4px;box-shadow:0 2px 6px rgba(0,0,0,0.3);pointer-events:none;white-space:nowrap">'
            f'REPLAY — {name} <span style="font-weight:normal">· {where}</span></div>')
        if banner != self.replay_banner.content:  # unchanged while paused: nothing to send
            self.replay_banner.content = banner
        if self._replay_shown != rp.path:
            self._replay_shown = rp.path
            self.replay_banner.visible = True
            self.replay_folder.visible = True
            self.replay_label.visible = True
        duration = max(math.ceil(rp.duration_s * 10.0) / 10.0, 0.1)  # whole steps of the slider
        if self.replay_timeline.max != duration:
            self.replay_timeline.max = duration
        with self._seek_lock:
            now = time.monotonic()
            dragging = self._seek_target is not None or now - self._seek_touched < SEEK_HOLD_S
            choosing = now - self._speed_touched < SEEK_HOLD_S
        if not dragging:
            self.replay_timeline.value = min(max(0.0, round(rp.position_s, 1)), duration)
        speed = f"{rp.speed:g}"
        if speed not in self.replay_speed.options:
            self.replay_speed.options = tuple(sorted({*self.replay_speed.options, speed}, key=float))
        if not choosing and self.replay_speed.value != speed:
            self.replay_speed.value = speed

    # === run control =================================================================================
    def _run_fields(self) -> tuple[str, object, object, str]:
        return (self.run_manoeuvre.value, self.run_speed.value, self.run_mu.value, self.run_strategy.value)

    def send_run(self, action_name: str, fields: tuple[str, object, object, str] | None = None
                 ) -> p.RunReply | None:
        """One run request. The fields are checked against the plant's ranges first (a refusal names the
        field and the range, nothing is clamped); an accepted request waits (up to ``run_settle_s``) for the
        plant to report the mode it asked for, and the reply says the mode after the request."""
        action = {"Start": p.RunAction.START, "Stop": p.RunAction.STOP, "Reset": p.RunAction.RESET}[action_name]
        manoeuvre, speed, mu_text, strategy = fields if fields is not None else self._run_fields()
        parsed = parse_run_inputs(speed, mu_text)
        if isinstance(parsed, str):
            self._run_reply(action_name, False, f"{action_name} not sent: {parsed}")
            return None
        speed_mps, mu = parsed
        sent_ns = time.monotonic_ns()
        try:
            reply = self.run_client.request(
                action, manoeuvre=manoeuvre, speed_mps=speed_mps, mu=mu, strategy=Strategy[strategy])
        except (rpc.RemoteError, rpc.RequestTimeout) as exc:
            self._run_reply(action_name, False, f"{action_name} failed: {exc}")
            return None
        if not reply.accepted:
            self._run_reply(action_name, False, f"{action_name} refused: {reply.reason} (plant "
                                                 f"{reply.plant_mode.name}, run {reply.run_id})")
            return reply
        want = PlantMode.RUNNING if action is p.RunAction.START else PlantMode.IDLE
        deadline = time.monotonic() + self.run_settle_s
        mode = None
        while True:
            st = self.model.plant
            if st is not None and self.model.plant_rx_ns > sent_ns:
                mode = st.plant_mode
                if mode is want:
                    break
            if time.monotonic() > deadline or self._stop.is_set():
                break
            time.sleep(0.02)
        if mode is want:
            self._run_reply(action_name, True, f"{action_name} accepted: plant now {mode.name} (run "
                                               f"{reply.run_id})", mode=mode)
        else:
            now = "no plant state since" if mode is None else f"plant still {mode.name}"
            self._run_reply(action_name, False, f"{action_name} accepted, but {now} after "
                                                f"{self.run_settle_s:g} s (expected {want.name})", mode=mode)
        return reply

    def _run_reply(self, action: str, ok: bool, text: str, mode: PlantMode | None = None) -> None:
        colour = COLOURS["ok"] if ok else COLOURS["error"]
        self.last_run_reply = text
        self._run_seq += 1
        self.run_reply.content = (f"<div id='hil-run-reply' data-seq='{self._run_seq}' data-action='{action}' "
                                  f"data-ok='{str(ok).lower()}' "
                                  f"data-mode='{mode.name if mode is not None else ''}' "
                                  f"style='color:{colour}'>{html.escape(text)}</div>")


def _us(x: float) -> str:
    if not math.isfinite(x):
        return "∞" if x > 0 else "–"
    return f"{x / 1000:.2f} ms" if x >= 1000 else f"{x:.0f} µs"


def _hist_html(kind: str, title: str, history: TimingHistory, p50_us: float, p99_us: float) -> str:
    """A cyclictest-style histogram as HTML bars: the last minute's counts per bin, and since start."""
    if not history.measured(kind):
        return f'<div data-kind="{kind}"><b>{html.escape(title)}</b>: not measured</div>'
    recent, total = history.recent(kind), history.total[kind]
    peak = max(max(recent), 1)
    rows = []
    for i, (n_recent, n_total) in enumerate(zip(recent, total, strict=True)):
        lo = HIST_EDGES_US[i]
        label = f"≥ {_us(lo)}" if i + 1 == len(HIST_EDGES_US) else f"{_us(lo)} – {_us(HIST_EDGES_US[i + 1])}"
        width = 100.0 * n_recent / peak
        rows.append(f'<tr data-bin="{i}"><td style="white-space:nowrap">{label}</td>'
                    f'<td style="width:55%"><div style="background:#1f77b4;height:0.8em;width:{width:.1f}%"></div></td>'
                    f'<td data-recent="{n_recent}" style="text-align:right">{n_recent}</td>'
                    f'<td data-total="{n_total}" style="text-align:right">{n_total}</td></tr>')
    return (f'<div data-kind="{kind}" style="margin-bottom:0.6em"><b>{html.escape(title)}</b><br>'
            f'last window: p50 <span data-p50>{_us(p50_us)}</span>, p99 <span data-p99>{_us(p99_us)}</span> · '
            f"last {TIMING_RECENT_S:.0f} s: p99 ≤ {_us(history.bound_us(recent, 0.99))} · "
            f"since start: p99 ≤ {_us(history.bound_us(total, 0.99))}"
            '<table style="width:100%;border-collapse:collapse"><tr><th>bin</th><th></th>'
            f'<th>last {TIMING_RECENT_S:.0f} s</th><th>since start</th></tr>' + "".join(rows) + "</table></div>")


def _param_table_html(rows: list[ParamTableRow], *, total: int, changed: int, diff: bool) -> str:
    """The parameter table, grouped by block: symbol, name, unit, working, reference, min, max, default, and
    a ● where working differs from reference; 🔒 marks what the loop cannot honour."""
    cells = (("", 3, ""), ("symbol", 10, ""), ("parameter", 29, ""), ("unit", 9, ""), ("working", 12, "right"),
             ("ref.", 11, "right"), ("min … max", 16, "right"), ("default", 10, "right"))
    head = "".join(f'<col style="width:{w}%">' for _, w, _ in cells)
    titles = "".join(f'<th style="text-align:{a or "left"};overflow:hidden;text-overflow:ellipsis">{c}</th>'
                     for c, _, a in cells)
    out = [f'<div id="hil-param-table" data-rows="{len(rows)}" data-total="{total}" data-changed="{changed}" '
           f'data-diff="{str(diff).lower()}" style="font-size:0.7em;max-height:60vh;overflow:auto">',
           f'<div style="color:#555">{len(rows)} of {total} parameters shown · {changed} changed vs reference (●)'
           + (" · diff view: changed only" if diff else "") + " · 🔒 read-only</div>",
           f'<table style="width:100%;table-layout:fixed;border-collapse:collapse"><colgroup>{head}</colgroup>'
           f"<tr>{titles}</tr>"]
    block = None
    num = "text-align:right;white-space:nowrap;overflow:hidden;text-overflow:ellipsis"
    for r in rows:
        if r.block != block:
            block = r.block
            n = sum(1 for x in rows if x.block == block)
            out.append(f'<tr class="hil-block" data-block="{html.escape(block)}"><th colspan="{len(cells)}" '
                       f'style="text-align:left;background:#eef;padding-top:2px">block {html.escape(block)} '
                       f"({n} shown)</th></tr>")
        mark = "●" if r.changed else ""
        lock = f' <span title="{html.escape(r.read_only)}">🔒</span>' if r.read_only else ""
        bg = "background:#fff4e6;" if r.changed else ""
        out.append(
            f'<tr class="hil-param" data-name="{html.escape(r.name)}" data-changed="{str(r.changed).lower()}" '
            f'data-readonly="{str(bool(r.read_only)).lower()}" data-working="{r.working}" '
            f'data-reference="{r.reference}" data-unit="{html.escape(r.unit)}" '
            f'style="{bg}border-top:1px solid #eee;vertical-align:top">'
            f'<td style="color:{COLOURS["warn"]}">{mark}</td><td style="overflow-wrap:anywhere">{html.escape(r.symbol)}'
            f'</td><td style="overflow-wrap:anywhere">{html.escape(r.readable)}{lock}<br>'
            f'<span style="color:#777">{html.escape(r.name)}</span></td>'
            f'<td style="overflow-wrap:anywhere">{html.escape(r.unit)}</td>'
            f'<td style="{num}"><b>{r.working}</b></td><td style="{num}">{r.reference}</td>'
            f'<td style="text-align:right;overflow-wrap:anywhere">{r.min} … {r.max}</td>'
            f'<td style="{num}">{r.default}</td></tr>')
    out.append("</table></div>")
    return "".join(out)


def _fmt(x: float, digits: int = 1) -> str:
    return "–" if not math.isfinite(x) else f"{x:.{digits}f}"


def _sev_colour(sev: p.Severity) -> str:
    return COLOURS["error"] if sev >= p.Severity.ERROR else COLOURS["warn"] if sev >= p.Severity.WARNING else "#333"


__all__ = ["Dashboard", "Finding"]
