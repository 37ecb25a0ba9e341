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

from hil.core.types import CtrlMode
from hil.telemetry import payloads as p
from hil.timing import HIST_EDGES_US, hist_quantile_bound_us

DEG = 180.0 / math.pi
REPLAY_FRESH_S = 1.5    # ReplayStatus comes at 5 Hz: older than this, the replay has stopped
RECORDER_FRESH_S = 3.0  # RecorderStatus comes at 1 Hz: older than this, no recorder is up


class Ch:
    """Channel indices of the rolling buffer (named, never bare numbers)."""

    YAW_RATE, YAW_RATE_REF, BETA, BETA_REF, A_Y = 0, 1, 2, 3, 4
    FRONT_CMD, FRONT_ACT, REAR_CMD, REAR_ACT = 5, 6, 7, 8
    T_FL, T_FR, T_RL, T_RR = 9, 10, 11, 12
    ETA_4WD, ETA_FWS, ETA_RWS = 13, 14, 15
    COUNT = 16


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
    def __init__(self, *, window_s: float = 10.0, rate_hz: float = 100.0) -> None:
        self.buffer = RollingBuffer(int(window_s * rate_hz), Ch.COUNT)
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

    # --- recorder and replay status (any thread) ----------------------------------------------------------
    def ingest_replay(self, msg: p.ReplayStatus, receive_ns: int) -> None:
        with self._status_lock:
            self._replay = (msg, receive_ns)

    def ingest_recorder(self, msg: p.RecorderStatus, receive_ns: int) -> None:
        with self._status_lock:
            self._recorder = (msg, receive_ns)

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
        row[Ch.YAW_RATE_REF] = msg.omega_r_ref_radps * DEG
        row[Ch.BETA_REF] = msg.beta_ref_rad * DEG
        row[Ch.FRONT_CMD] = 0.5 * (msg.steer_cmd_rad[0] + msg.steer_cmd_rad[1]) * DEG
        row[Ch.REAR_CMD] = 0.5 * (msg.steer_cmd_rad[2] + msg.steer_cmd_rad[3]) * DEG
        row[Ch.ETA_4WD] = msg.eta_4wd
        row[Ch.ETA_FWS] = msg.eta_fws
        row[Ch.ETA_RWS] = msg.eta_rws

    def ingest_plant(self, msg: p.PlantState, receive_ns: int) -> None:
        prev = self.plant
        self.plant = msg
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
        if prev is None or msg.t_ns < prev.t_ns or msg.scenario != prev.scenario:
            self.trail.clear()
        if not self.trail or math.hypot(msg.x_m - self.trail[-1][0], msg.y_m - self.trail[-1][1]) > 0.5:
            self.trail.append((msg.x_m, msg.y_m))

    def ingest_health(self, msg: p.Health, receive_ns: int) -> None:
        self.health[msg.service] = (msg, receive_ns)
        self.timing.setdefault(msg.service, TimingHistory()).add(msg, receive_ns)

    def window(self, stride: int) -> tuple[np.ndarray, np.ndarray]:
        return self.buffer.ordered(stride)


@dataclass(frozen=True)
class Finding:
    level: str  # "ok", "warn", "error"
    what: str


def assess(model: DashboardModel, now_ns: int, *, nominal_period_us: float = 10_000.0) -> list[Finding]:
    """What is wrong right now, worst first (openpilot's timing acceptance: mean period within 3 %,
    std/period <= 0.35; DESIGN.md §8). Empty when all is well."""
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
        if h.e2e_errors:
            out.append(Finding("error", f"{service}: {h.e2e_errors} E2E errors"))
        if h.timeouts:
            out.append(Finding("error", f"{service}: {h.timeouts} timeouts"))
        if h.overruns:
            out.append(Finding("warn", f"{service}: {h.overruns} overruns"))
        if math.isfinite(h.bus_load_pct) and h.bus_load_pct > 70.0:
            out.append(Finding("warn", f"{service}: bus load {h.bus_load_pct:.0f} %"))
        if h.telemetry_dropped:
            out.append(Finding("warn", f"{service}: {h.telemetry_dropped} telemetry samples dropped"))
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
