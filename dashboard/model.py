"""Dashboard data model, free of viser: rolling buffers, decimation, telemetry lag and health checks.

The dashboard's GUI thread feeds decoded samples in (``ingest_plant`` / ``ingest_controller``) and
reads decimated windows out (``window``) at its own frame rate. Plant and controller samples arrive
separately; each plant sample is stored with the latest controller sample (sample-and-hold), so every
plot has one shared time axis (the plant's ``t_ns``).

The recorder's and a replay's status (``hil/recorder/status``, ``hil/replay/status``) arrive from the render
thread and from control replies on a worker thread, so they sit behind a lock. A replay is *active* while its
status is fresh (``REPLAY_FRESH_S``): the dashboard then marks everything it shows as replayed.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hil.core.types import MU_MAX, MU_MIN, CtrlMode, PlantFlags, PlantMode
from hil.telemetry import payloads as p
from hil.timing import HIST_EDGES_US, hist_quantile_bound_us

DEG = 180.0 / math.pi
HISTORY_S = 600.0     # the whole-run history the plots can scrub through (100 Hz rows)
REPLAY_FRESH_S = 1.5    # ReplayStatus comes at 5 Hz: older than this, the replay has stopped
RECORDER_FRESH_S = 3.0  # RecorderStatus comes at 1 Hz: older than this, no recorder is up
BUS_FRESH_S = 3.0       # the broker's load is polled at 1 Hz: older than this, no timed broker answers
BUS_LOAD_WARN_PCT = 70.0
# A service's CAN node by its Health's can_state: (assess level, words); "" is a bus that keeps no node state.
CAN_STATES = {"active": ("ok", "error-active"), "warning": ("warn", "error-active, at the warning limit"),
              "passive": ("warn", "error-passive"), "bus_off": ("error", "bus-off")}


@dataclass(frozen=True)
class BusLoad:
    """What the broker of a timed local bus measured over its last window (hil.busctl.stats): the bits of the
    frames it delivered, counted as `canbusload -e` counts them, over the bits the window holds."""

    channel: str
    load_pct: float
    busy_pct: float        # the share of the window the bus was not idle (error frames and stuck time too)
    window_ns: int
    window_bits: int
    bitrate_bps: int
    error_frames: int      # since the broker started
    receive_ns: int


class Ch:
    """Channel indices of the rolling buffer (named, never bare numbers)."""

    YAW_RATE, YAW_RATE_REF, BETA, BETA_REF, A_Y = 0, 1, 2, 3, 4
    FRONT_CMD, FRONT_ACT, REAR_CMD, REAR_ACT = 5, 6, 7, 8
    T_FL, T_FR, T_RL, T_RR = 9, 10, 11, 12
    ETA_4WD, ETA_FWS, ETA_RWS = 13, 14, 15
    DEGRADED = 16  # 1 while the controller is not NORMAL (its references are then not shown: NaN)
    COUNT = 17


@dataclass(frozen=True, kw_only=True)
class PlotSpec:
    key: str
    title: str
    unit: str
    channels: tuple[tuple[int, str, str], ...]  # (channel, label, colour)


PLOTS: tuple[PlotSpec, ...] = (
    PlotSpec(key="yaw", title="yaw rate vs reference", unit="deg/s",
             channels=((Ch.YAW_RATE, "r", "#1f77b4"), (Ch.YAW_RATE_REF, "r_ref", "#d62728"))),
    PlotSpec(key="beta", title="sideslip beta vs reference", unit="deg",
             channels=((Ch.BETA, "beta", "#1f77b4"), (Ch.BETA_REF, "beta_ref", "#d62728"))),
    PlotSpec(key="ay", title="lateral acceleration a_y", unit="m/s^2", channels=((Ch.A_Y, "a_y", "#2ca02c"),)),
    PlotSpec(key="front", title="front steer: commanded vs actual", unit="deg",
             channels=((Ch.FRONT_CMD, "cmd", "#ff7f0e"), (Ch.FRONT_ACT, "actual", "#1f77b4"))),
    PlotSpec(key="rear", title="rear steer: commanded vs actual", unit="deg",
             channels=((Ch.REAR_CMD, "cmd", "#ff7f0e"), (Ch.REAR_ACT, "actual", "#1f77b4"))),
    PlotSpec(key="torque", title="wheel torques (actual)", unit="N*m",
             channels=((Ch.T_FL, "FL", "#1f77b4"), (Ch.T_FR, "FR", "#ff7f0e"), (Ch.T_RL, "RL", "#2ca02c"),
                       (Ch.T_RR, "RR", "#d62728"))),
    PlotSpec(key="eta", title="coordination weights eta", unit="-",
             channels=((Ch.ETA_4WD, "eta_4WD", "#9467bd"), (Ch.ETA_FWS, "eta_FWS", "#1f77b4"),
                       (Ch.ETA_RWS, "eta_RWS", "#2ca02c"))),
)


class RollingBuffer:
    """Fixed-capacity ring of (t, channels) rows."""

    def __init__(self, capacity: int, n_channels: int) -> None:
        self.capacity = capacity
        self.t = np.zeros(capacity)
        self.data = np.zeros((n_channels, capacity))
        self.n = 0
        self._i = 0

    def append(self, t_s: float, row: np.ndarray) -> None:
        i = self._i
        if self.n and t_s < self.t[(i - 1) % self.capacity]:
            self.clear()  # time went backwards: a new run or a reset
            i = 0
        self.t[i] = t_s
        self.data[:, i] = row
        self._i = (i + 1) % self.capacity
        self.n = min(self.n + 1, self.capacity)

    def clear(self) -> None:
        self.n = 0
        self._i = 0

    def ordered(self, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(t, data) oldest first, every ``stride``-th row, always ending with the newest row."""
        idx = np.arange(self.n) if self.n < self.capacity else (np.arange(self.capacity) + self._i) % self.capacity
        if stride > 1 and len(idx):
            idx = idx[::-1][::stride][::-1]
        return self.t[idx], self.data[:, idx]


@dataclass
class LagStats:
    """Publish-to-receive lag (same machine: both ends use CLOCK_MONOTONIC)."""

    window: deque = field(default_factory=lambda: deque(maxlen=500))

    def add(self, lag_ns: int) -> None:
        self.window.append(lag_ns)

    def percentile_ms(self, q: float) -> float:
        if not self.window:
            return math.nan
        return float(np.percentile(np.fromiter(self.window, float), q)) / 1e6


TIMING_RECENT_S = 60.0     # the Timing panel's "last minute" histograms
TIMING_SERIES_S = 300.0    # ... and how far back its p50 / p99 plot reaches


class TimingHistory:
    """One service's lateness and latency from its 1 Hz health: histograms over the last minute and since the
    service started (a cycle counter that goes back means it restarted), and the windows' p50 / p99 as series."""

    KINDS = ("lateness", "latency")

    def __init__(self) -> None:
        self._reset()

    def _reset(self) -> None:
        self.windows: deque[tuple[int, dict[str, tuple[int, ...]]]] = deque()  # (receive_ns, kind -> counts)
        self.total = {k: [0] * len(HIST_EDGES_US) for k in self.KINDS}
        self.series: deque[tuple[float, float, float, float, float]] = deque()  # t_s, lat p50/p99, lateness p50/p99
        self.last: p.Health | None = None
        self._cycle = -1

    def add(self, h: p.Health, receive_ns: int) -> None:
        if h.cycle < self._cycle:
            self._reset()
        self.last = h
        self._cycle = h.cycle
        hists = {"lateness": h.lateness_hist, "latency": h.latency_hist}
        for kind, counts in hists.items():
            if len(counts) == len(HIST_EDGES_US):
                self.total[kind] = [a + b for a, b in zip(self.total[kind], counts, strict=True)]
        self.windows.append((receive_ns, hists))
        while receive_ns - self.windows[0][0] > TIMING_RECENT_S * 1e9:
            self.windows.popleft()
        t_s = receive_ns / 1e9
        self.series.append((t_s, h.latency_us, h.latency_p99_us, h.lateness_p50_us, h.lateness_p99_us))
        while t_s - self.series[0][0] > TIMING_SERIES_S:
            self.series.popleft()

    def recent(self, kind: str) -> list[int]:
        out = [0] * len(HIST_EDGES_US)
        for _, hists in self.windows:
            counts = hists[kind]
            if len(counts) == len(out):
                out = [a + b for a, b in zip(out, counts, strict=True)]
        return out

    def measured(self, kind: str) -> bool:
        return sum(self.total[kind]) > 0

    @staticmethod
    def bound_us(counts, q: float) -> float:
        return hist_quantile_bound_us(counts, q)


class DashboardModel:
    def __init__(self, *, window_s: float = 10.0, rate_hz: float = 100.0, history_s: float = HISTORY_S) -> None:
        self.buffer = RollingBuffer(int(window_s * rate_hz), Ch.COUNT)
        self.history = RollingBuffer(int(history_s * rate_hz), Ch.COUNT)  # the whole run (a new run clears it)
        self.window_s = window_s
        self.plant: p.PlantState | None = None
        self.ctrl: p.ControllerState | None = None
        self.health: dict[str, tuple[p.Health, int]] = {}  # service -> (payload, receive_ns)
        self.timing: dict[str, TimingHistory] = {}
        self.events: deque[p.Event] = deque(maxlen=50)
        self.lag = LagStats()
        self.trail: deque[tuple[float, float]] = deque(maxlen=600)
        self.plant_count = 0
        self.ctrl_count = 0
        self._row = np.zeros(Ch.COUNT)
        self._status_lock = threading.Lock()
        self._replay: tuple[p.ReplayStatus, int] | None = None      # (status, receive_ns)
        self._recorder: tuple[p.RecorderStatus, int] | None = None
        self._bus: BusLoad | None = None
        self.counters: dict[str, CounterHistory] = {}
        self.plant_rx_ns = 0                       # receive time of the newest plant state
        self.run_outcome: RunOutcome | None = None  # how the last run ended (or that one runs)
        self.run_event: p.Event | None = None       # the plant's last run_start / run_stop / run_end event

    # --- recorder and replay status (any thread) ----------------------------------------------------------
    def ingest_replay(self, msg: p.ReplayStatus, receive_ns: int) -> None:
        with self._status_lock:
            self._replay = (msg, receive_ns)

    def ingest_recorder(self, msg: p.RecorderStatus, receive_ns: int) -> None:
        with self._status_lock:
            self._recorder = (msg, receive_ns)

    def ingest_bus(self, load: BusLoad | None) -> None:
        """The broker's latest figures (None: no timed broker answered)."""
        with self._status_lock:
            self._bus = load

    def bus(self, now_ns: int) -> BusLoad | None:
        """The broker's measured load while it answers (fresh within BUS_FRESH_S), else None."""
        with self._status_lock:
            load = self._bus
        if load is None or now_ns - load.receive_ns > BUS_FRESH_S * 1e9:
            return None
        return load

    def replay(self, now_ns: int) -> p.ReplayStatus | None:
        """The replay's last status while a replay runs (fresh within REPLAY_FRESH_S), else None."""
        with self._status_lock:
            entry = self._replay
        if entry is None or now_ns - entry[1] > REPLAY_FRESH_S * 1e9:
            return None
        return entry[0]

    def recorder(self, now_ns: int) -> p.RecorderStatus | None:
        """The recorder's last status while one is up (fresh within RECORDER_FRESH_S), else None."""
        with self._status_lock:
            entry = self._recorder
        if entry is None or now_ns - entry[1] > RECORDER_FRESH_S * 1e9:
            return None
        return entry[0]

    def ingest_controller(self, msg: p.ControllerState, receive_ns: int) -> None:
        self.ctrl = msg
        self.ctrl_count += 1
        self.lag.add(receive_ns - msg.timestamp_ns)
        row = self._row
        # A controller that is not NORMAL publishes references of 0 that it does not track: shade the cycles
        # (Ch.DEGRADED) and leave the references out (NaN) rather than draw a drop to 0.
        degraded = msg.mode is not CtrlMode.NORMAL
        row[Ch.DEGRADED] = 1.0 if degraded else 0.0
        row[Ch.YAW_RATE_REF] = math.nan if degraded else msg.omega_r_ref_radps * DEG
        row[Ch.BETA_REF] = math.nan if degraded else msg.beta_ref_rad * DEG
        row[Ch.FRONT_CMD] = 0.5 * (msg.steer_cmd_rad[0] + msg.steer_cmd_rad[1]) * DEG
        row[Ch.REAR_CMD] = 0.5 * (msg.steer_cmd_rad[2] + msg.steer_cmd_rad[3]) * DEG
        row[Ch.ETA_4WD] = msg.eta_4wd
        row[Ch.ETA_FWS] = msg.eta_fws
        row[Ch.ETA_RWS] = msg.eta_rws

    def ingest_event(self, msg: p.Event) -> None:
        self.events.append(msg)
        if msg.code in ("run_start", "run_stop", "run_end"):
            self.run_event = msg

    def ingest_plant(self, msg: p.PlantState, receive_ns: int) -> None:
        prev = self.plant
        self.plant = msg
        self.plant_rx_ns = receive_ns
        if (prev is not None and prev.plant_mode in (PlantMode.RUNNING, PlantMode.SAFE)
                and msg.plant_mode in (PlantMode.FINISHED, PlantMode.IDLE)):
            # The state of the run's last cycle: a stop parks the plant where it was, a finish on its last t.
            last = msg if msg.plant_mode is PlantMode.FINISHED else prev
            kind, text = run_outcome_of(last, stopped=msg.plant_mode is PlantMode.IDLE)
            self.run_outcome = RunOutcome(kind, text, receive_ns)
        if msg.plant_mode is PlantMode.RUNNING and (prev is None or prev.plant_mode is not PlantMode.RUNNING
                                                    or msg.t_ns < prev.t_ns):
            self.run_outcome = RunOutcome("running", f"running {msg.scenario or msg.manoeuvre.name}", receive_ns)
        self.plant_count += 1
        self.lag.add(receive_ns - msg.timestamp_ns)
        row = self._row
        row[Ch.YAW_RATE] = msg.yaw_rate_radps * DEG
        row[Ch.BETA] = msg.beta_rad * DEG
        row[Ch.A_Y] = msg.a_y_mps2
        row[Ch.FRONT_ACT] = 0.5 * (msg.steer_actual_rad[0] + msg.steer_actual_rad[1]) * DEG
        row[Ch.REAR_ACT] = 0.5 * (msg.steer_actual_rad[2] + msg.steer_actual_rad[3]) * DEG
        row[Ch.T_FL:Ch.T_RR + 1] = msg.torque_actual_nm
        if prev is None or msg.t_ns != prev.t_ns:  # a stopped or finished plant repeats its last t_ns
            self.buffer.append(msg.t_ns / 1e9, row)
            self.history.append(msg.t_ns / 1e9, row)
        if prev is None or msg.t_ns < prev.t_ns or msg.scenario != prev.scenario:
            self.trail.clear()
        if not self.trail or math.hypot(msg.x_m - self.trail[-1][0], msg.y_m - self.trail[-1][1]) > 0.5:
            self.trail.append((msg.x_m, msg.y_m))

    def ingest_health(self, msg: p.Health, receive_ns: int) -> None:
        self.health[msg.service] = (msg, receive_ns)
        self.timing.setdefault(msg.service, TimingHistory()).add(msg, receive_ns)
        self.counters.setdefault(msg.service, CounterHistory()).add(msg, receive_ns)

    def window(self, stride: int) -> tuple[np.ndarray, np.ndarray]:
        return self.buffer.ordered(stride)

    def newest_t(self) -> tuple[int, float] | None:
        """(rows held, time of the newest row): changes whenever the rolling window does."""
        b = self.buffer
        return None if b.n == 0 else (b.n, float(b.t[(b._i - 1) % b.capacity]))

    def history_span(self) -> tuple[float, float] | None:
        """(first, last) plant time [s] of the run's history, None before any row."""
        h = self.history
        if h.n == 0:
            return None
        first = h.t[0] if h.n < h.capacity else h.t[h._i]
        return float(first), float(h.t[(h._i - 1) % h.capacity])

    def window_at(self, end_s: float, span_s: float, max_points: int) -> tuple[np.ndarray, np.ndarray]:
        """The history's rows in [end_s - span_s, end_s], at most ``max_points`` (every k-th, ending at the
        last row of the span): a paused plot scrubbed to ``end_s``, or the whole run. Copies only those rows."""
        h = self.history
        idx = np.arange(h.n) if h.n < h.capacity else (np.arange(h.capacity) + h._i) % h.capacity
        t = h.t[idx]
        lo, hi = np.searchsorted(t, end_s - span_s, "left"), np.searchsorted(t, end_s, "right")
        sel = idx[lo:hi]
        if len(sel) > max_points:
            sel = sel[::-1][::math.ceil(len(sel) / max_points)][::-1]
        return h.t[sel], h.data[:, sel]


@dataclass(frozen=True)
class Finding:
    level: str  # "ok", "warn", "error"
    what: str


def assess(model: DashboardModel, now_ns: int, *, nominal_period_us: float = 10_000.0) -> list[Finding]:
    """What is wrong right now, worst first (openpilot's timing acceptance: mean period within 3 %,
    std/period <= 0.35; docs/design.md §9). Empty when all is well. Counters (E2E errors, timeouts, overruns,
    drops, degraded cycles) are flagged while they rose in the last ``RECENT_S``: a finding clears when its
    condition does, though the counts since start stay on the Status tab."""
    out: list[Finding] = []
    replaying = model.replay(now_ns) is not None
    for service, (h, rx_ns) in sorted(model.health.items()):
        age_s = (now_ns - rx_ns) / 1e9
        if age_s > 3.0 and replaying:
            continue  # a paused or sought replay: old health is the recording's, not a dead service
        if age_s > 3.0:
            out.append(Finding("error", f"{service}: no health for {age_s:.0f} s"))
            continue
        if math.isfinite(h.period_mean_us) and abs(h.period_mean_us - nominal_period_us) > 0.03 * nominal_period_us:
            out.append(Finding("warn", f"{service}: mean period {h.period_mean_us / 1000:.2f} ms (nominal "
                                       f"{nominal_period_us / 1000:.0f} ms)"))
        if math.isfinite(h.period_jitter_us) and h.period_jitter_us > 0.35 * nominal_period_us:
            out.append(Finding("warn", f"{service}: period jitter {h.period_jitter_us / 1000:.2f} ms"))
        counters = model.counters.get(service)
        if counters is not None:
            for c in COUNTERS:
                n = counters.recent(c.field, now_ns)
                if c.level is not None and n > 0:
                    out.append(Finding(c.level, f"{service}: {n} {c.label} in the last {RECENT_S:.0f} s"))
        if math.isfinite(h.bus_load_pct) and h.bus_load_pct > BUS_LOAD_WARN_PCT:
            out.append(Finding("warn", f"{service}: bus load {h.bus_load_pct:.0f} %"))
        level, words = CAN_STATES.get(h.can_state, ("ok", ""))
        if level != "ok":
            out.append(Finding(level, f"{service}: CAN node {words} (TEC {h.can_tec}, REC {h.can_rec})"))
    bus = model.bus(now_ns)
    if bus is not None and bus.load_pct > BUS_LOAD_WARN_PCT:
        out.append(Finding("warn", f"bus load {bus.load_pct:.0f} % (measured by the broker)"))
    if model.ctrl is not None:
        if model.ctrl.mode is not CtrlMode.NORMAL:
            level = "error" if model.ctrl.mode is CtrlMode.FAULT else "warn"
            out.append(Finding(level, f"controller mode {model.ctrl.mode.name}"))
        if model.ctrl.fault_flags:
            out.append(Finding("warn", f"controller fault flags 0x{model.ctrl.fault_flags:02x}"))
    lag95 = model.lag.percentile_ms(95)
    if math.isfinite(lag95) and lag95 > 50.0:
        out.append(Finding("warn", f"telemetry lag p95 {lag95:.0f} ms"))
    order = {"error": 0, "warn": 1, "ok": 2}
    return sorted(out, key=lambda f: order[f.level])


def fmt_bytes(n: int) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def fmt_clock(seconds: float) -> str:
    """m:ss.s (h:mm:ss beyond an hour)."""
    if not math.isfinite(seconds):
        return "–"
    seconds = max(0.0, seconds)
    if seconds >= 3600:
        h, rest = divmod(int(seconds), 3600)
        return f"{h}:{rest // 60:02d}:{rest % 60:02d}"
    m, sec = divmod(seconds, 60.0)
    return f"{int(m)}:{sec:04.1f}"


# === health counters: the last 10 s and since start ============================================================
RECENT_S = 10.0  # the Status tab's "last 10 s" window; assess() warns on what happened in it


@dataclass(frozen=True)
class CounterSpec:
    field: str          # the Health field
    label: str
    cumulative: bool    # True: the service counts since it started; False: the count of each 1 s window
    level: str | None   # assess()'s level when it rose in the last RECENT_S (None: shown, not flagged)


COUNTERS: tuple[CounterSpec, ...] = (
    CounterSpec("e2e_errors", "E2E errors", True, "error"),
    CounterSpec("timeouts", "timeouts", True, "error"),
    CounterSpec("overruns", "overruns", True, "warn"),
    CounterSpec("late_cycles", "late cycles (> 15 ms)", False, None),
    CounterSpec("telemetry_dropped", "telemetry drops", True, "warn"),
    CounterSpec("deadline_cycles", "deadline cycles", True, None),
    CounterSpec("held_cycles", "held-input cycles", True, None),
    CounterSpec("degraded_cycles", "degraded cycles", True, "warn"),
    CounterSpec("can_error_frames", "CAN error frames", True, "warn"),
    CounterSpec("can_enobufs", "CAN frames refused (ENOBUFS)", True, "warn"),
)


class CounterHistory:
    """One service's counters from its 1 Hz health, as running totals the dashboard can difference.

    Cumulative counters may go down (the plant's E2E counters restart with each run, a service restarts):
    a drop is taken as a restart of that counter, so the total keeps what was counted before. Window counters
    (``late_cycles``) are summed. ``recent`` is what was added in the last ``RECENT_S`` (counts a service had
    before the dashboard first heard it are in ``total`` only); ``total`` is since start."""

    def __init__(self) -> None:
        self._raw: dict[str, int] = {}
        self._offset: dict[str, int] = {c.field: 0 for c in COUNTERS}
        self._norm: dict[str, int] = {}
        self._base: dict[str, int] = {}  # before the first sample: counts whose time is unknown are not "recent"
        self.samples: deque[tuple[int, dict[str, int]]] = deque()

    def add(self, h: p.Health, receive_ns: int) -> None:
        norm: dict[str, int] = {}
        for c in COUNTERS:
            v = int(getattr(h, c.field))
            if c.cumulative:
                last = self._raw.get(c.field)
                if last is not None and v < last:
                    self._offset[c.field] += last
                self._raw[c.field] = v
                norm[c.field] = self._offset[c.field] + v
            else:
                norm[c.field] = self._norm.get(c.field, 0) + v
        if not self.samples:
            self._base = {c.field: (norm[c.field] if c.cumulative else 0) for c in COUNTERS}
        self._norm = norm
        self.samples.append((receive_ns, norm))
        # Keep one sample older than the window: the baseline of the deltas.
        while len(self.samples) > 2 and receive_ns - self.samples[1][0] >= RECENT_S * 1e9:
            self.samples.popleft()

    def total(self, name: str) -> int:
        return self._norm.get(name, 0)

    def recent(self, name: str, now_ns: int) -> int:
        if not self.samples:
            return 0
        cut = now_ns - RECENT_S * 1e9
        base = self._base[name]
        for t, norm in self.samples:
            if t <= cut:
                base = norm[name]
            else:
                break
        return self.total(name) - base


# === run outcome: what the last run did, from the plant's own state ============================================


@dataclass(frozen=True)
class RunOutcome:
    kind: str       # "finished" (passed), "failed", "timed_out", "stopped", "running"
    text: str
    receive_ns: int


def run_outcome_of(st: p.PlantState, *, stopped: bool) -> tuple[str, str]:
    """The verdict of a run that just ended with state ``st``: stopped by request (IDLE), or finished. A
    finished run short of the course end ran out of its time budget: that is a timeout, whatever else."""

    where = f"at {st.progress * 100:.0f} % of the course after {st.t_ns / 1e9:.1f} s"
    if stopped:
        return "stopped", f"stopped by request {where}"
    faults = []
    if st.cone_strikes:
        faults.append(f"{st.cone_strikes} cone strike{'s' if st.cone_strikes != 1 else ''}")
    if st.flags & PlantFlags.SPIN:
        faults.append("spun")
    if st.flags & PlantFlags.OFF_COURSE:
        faults.append("off course")
    if st.progress < 0.999:
        return "timed_out", (f"timed out {where} (time budget spent before the course end)"
                             + (f"; {', '.join(faults)}" if faults else ""))
    if faults:
        return "failed", f"completed in {st.t_ns / 1e9:.1f} s, failed: {', '.join(faults)}"
    return "finished", f"completed in {st.t_ns / 1e9:.1f} s, passed"


# === run request validation: the plant's accepted ranges, in the user's units ==================================
# hil.telemetry.run.check_run_request: entry speed in (0, 80] m/s, mu in [MU_MIN, MU_MAX].
SPEED_MAX_KMH = 80.0 * 3.6


def parse_run_inputs(speed_text: str, mu_text: str) -> tuple[float, float] | str:
    """(speed_mps, mu) from the Run panel's fields, or the reason they are refused (nothing is clamped)."""
    try:
        kmh = float(str(speed_text).strip())
    except ValueError:
        return f"entry speed {speed_text!r} is not a number (km/h)"
    if not (math.isfinite(kmh) and 0.0 < kmh <= SPEED_MAX_KMH):
        return f"entry speed {kmh:g} km/h out of range (0, {SPEED_MAX_KMH:g}] km/h"
    try:
        mu = float(str(mu_text).strip())
    except ValueError:
        return f"road mu {mu_text!r} is not a number"
    if not (math.isfinite(mu) and MU_MIN <= mu <= MU_MAX):
        return f"road mu {mu:g} out of range [{MU_MIN:g}, {MU_MAX:g}]"
    return min(kmh / 3.6, 80.0), mu


# === page-side lag and the adaptive push rate ==================================================================
# viser has no hook for the page's own JavaScript, but the page answers a localStorage read from its message
# loop, which runs in its render loop (viser's client drains its message queue once per frame): the round trip
# server -> page -> server of such a read is how far behind the page is in applying what was pushed.
PAGE_PROBE_S = 1.0          # one probe per page per second
PAGE_PROBE_TIMEOUT_S = 3.0  # no answer by then: the page is not rendering (a hidden tab): left out of the rate
PAGE_FRESH_S = 10.0         # a page's probes count this long (a closed page drops out)


class PageLag:
    """Per page (viser client id), the probe round trips of the last PAGE_FRESH_S."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rtt: dict[int, deque[tuple[int, float]]] = {}
        self._stalled: dict[int, int] = {}  # client -> receive_ns of the last probe that timed out

    def add(self, client_id: int, rtt_s: float, now_ns: int) -> None:
        with self._lock:
            self._rtt.setdefault(client_id, deque(maxlen=30)).append((now_ns, rtt_s))
            self._stalled.pop(client_id, None)

    def stalled(self, client_id: int, now_ns: int) -> None:
        with self._lock:
            self._stalled[client_id] = now_ns

    def pages(self, now_ns: int) -> dict[int, float]:
        """client -> p50 round trip [s] of the pages that answered in the last PAGE_FRESH_S."""
        out = {}
        with self._lock:
            for cid, d in self._rtt.items():
                fresh = [r for t, r in d if now_ns - t <= PAGE_FRESH_S * 1e9]
                if fresh and cid not in self._stalled:
                    out[cid] = float(np.median(fresh))
        return out

    def stalled_pages(self, now_ns: int) -> int:
        with self._lock:
            return sum(1 for t in self._stalled.values() if now_ns - t <= PAGE_FRESH_S * 1e9)

    def slowest_s(self, now_ns: int) -> float | None:
        pages = self.pages(now_ns)
        return max(pages.values()) if pages else None


class AdaptiveRate:
    """The GUI push rate: about ``per_frame`` updates per frame of the slowest rendering page, within
    [min_hz, max_hz]; the full rate while no page answers. Pushing faster than a page renders only makes
    it apply updates nobody sees (viser's client applies every queued message each frame)."""

    def __init__(self, max_hz: float, min_hz: float = 2.0, per_frame: float = 1.5, gain: float = 0.5) -> None:
        self.max_hz = max_hz
        self.min_hz = min(min_hz, max_hz)
        self.per_frame = per_frame
        self.gain = gain
        self.hz = max_hz

    def update(self, page_lag_s: float | None) -> float:
        if page_lag_s is None or not math.isfinite(page_lag_s) or page_lag_s <= 0:
            target = self.max_hz
        else:
            target = min(self.max_hz, max(self.min_hz, self.per_frame / page_lag_s))
        self.hz = min(self.max_hz, max(self.min_hz, self.hz + self.gain * (target - self.hz)))
        return self.hz
