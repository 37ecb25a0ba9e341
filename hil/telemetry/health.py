"""Loop statistics for the 1 Hz health topic, shared by the services' telemetry edges."""

from __future__ import annotations

import math
from dataclasses import dataclass

LATE_NS = 15_000_000  # a 10 ms cycle that took over 15 ms counts as late
FRAME_BITS_WORST = 135  # an 8-byte classic frame with worst-case stuffing (docs/design.md §3)


@dataclass(frozen=True, slots=True)
class PeriodStats:
    mean_us: float
    jitter_us: float
    max_us: float
    late: int


def period_stats(periods_ns: list[int], nominal_ns: int = 10_000_000) -> PeriodStats:
    """Mean, standard deviation and maximum of the cycle periods of one health window."""
    periods = periods_ns or [nominal_ns]
    mean = sum(periods) / len(periods)
    jitter = math.sqrt(sum((x - mean) ** 2 for x in periods) / len(periods))
    return PeriodStats(mean / 1000, jitter / 1000, max(periods) / 1000, sum(1 for x in periods if x > LATE_NS))


def can_node_fields(bus, stats) -> dict:
    """The Health fields of a service's CAN node: the state and counters its bus keeps (hil.localbus tracks
    them from the error frames it receives; other buses have none), and the service's own counts in `stats`
    (`enobufs`, `error_frames`)."""
    state = getattr(bus, "error_state", None)
    out = {"can_enobufs": getattr(stats, "enobufs", 0), "can_error_frames": getattr(stats, "error_frames", 0)}
    if state is not None:
        out.update(can_state=str(getattr(state, "value", state)), can_tec=int(bus.tec), can_rec=int(bus.rec))
    return out


def bus_load_pct(frames: int, window_s: float, bitrate_bps: int = 500_000) -> float:
    """Worst-case bus load of `frames` 8-byte frames seen in `window_s`."""
    return 100.0 * FRAME_BITS_WORST * frames / (bitrate_bps * window_s)
