"""Loop timing: per-cycle stage timestamps for the latency and jitter suites, and the real-time set-up of a
service process (scheduling class, memory locking, CPU affinity, garbage collector).

**Stage timestamps** are `time.monotonic_ns()` on one host, taken at the service edges, one row per cycle:

* plant (`PLANT_COLUMNS`): the cycle's deadline, the wake-up (the rate keeper's return; the interval's
  physics steps and the sensor frames follow), the sensor TX (after the burst left), the receipt of the
  controller's CTRL_STATUS answering that cycle (-1: none in the interval) and the physics step of the
  interval that first applies it (-1);
* controller (`CONTROLLER_COLUMNS`): the receipt of the cycle's PLANT_STATUS (its last sensor frame; -1 for a
  deadline cycle), compute start and end, command TX (after the burst left), the answered cycle, whether the
  deadline timer ran it, the mode and the fault flags.

A service started with `--timing-out DIR` keeps them in memory (a row is a tuple; an hour is 360 000 rows) and
writes `timing_<role>.npz` when it stops. `hil bench` joins the two on the cycle.

**Real-time set-up** (`realtime_setup`), docs/design.md §9: SCHED_FIFO at a modest priority, `mlockall`, an optional
CPU, then `gc.freeze()` and `gc.disable()`; the loop calls `gc_when_idle` where it has slack, so a collection
never lands inside a cycle. Each step falls back with a notice (returned and printed) where the system does
not permit it.
"""

from __future__ import annotations

import bisect
import ctypes
import ctypes.util
import gc
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

from hil import argtypes

PLANT_COLUMNS = ("cycle", "deadline_ns", "wake_ns", "tx_ns", "cmd_rx_ns", "apply_step")
CONTROLLER_COLUMNS = ("cycle", "rx_ns", "start_ns", "end_ns", "tx_ns", "deadline", "mode", "flags")
# Bins of the lateness and latency histograms in the health topic, µs, log-spaced as one reads a cyclictest
# histogram: bin i counts [HIST_EDGES_US[i], HIST_EDGES_US[i + 1]); the first also takes anything below 20 µs
# (an early wake-up), the last anything from 50 ms up (a stall of five cycles).
HIST_EDGES_US = (0, 20, 50, 100, 200, 500, 1_000, 2_000, 5_000, 10_000, 20_000, 50_000)
MAX_ROWS = 2_000_000  # ~5.5 h at 100 Hz; beyond that the oldest half is dropped


def histogram_us(values_ns) -> tuple[int, ...]:
    """Counts of ``values_ns`` (ns) in the bins of ``HIST_EDGES_US``."""
    counts = [0] * len(HIST_EDGES_US)
    for v in values_ns:
        counts[max(0, bisect.bisect_right(HIST_EDGES_US, v / 1000) - 1)] += 1
    return tuple(counts)


def hist_quantile_bound_us(counts, q: float) -> float:
    """An upper bound of the ``q`` quantile (0..1) of a ``histogram_us`` result: the upper edge of the bin that
    holds it (inf for the last bin, NaN for an empty histogram)."""
    total = sum(counts)
    if total == 0:
        return math.nan
    rank = max(1, math.ceil(q * total))
    seen = 0
    for i, c in enumerate(counts):
        seen += c
        if seen >= rank:
            return float(HIST_EDGES_US[i + 1]) if i + 1 < len(HIST_EDGES_US) else math.inf
    return math.inf


class TimingLog:
    """Rows of one service's stage timestamps; `save` writes them as numpy columns."""

    def __init__(self, role: str, columns: tuple[str, ...]):
        self.role = role
        self.columns = columns
        self.rows: list[tuple] = []
        self.dropped = 0

    def add(self, row: tuple) -> None:
        rows = self.rows
        rows.append(row)
        if len(rows) > MAX_ROWS:
            half = len(rows) // 2
            del rows[:half]
            self.dropped += half

    def arrays(self) -> dict[str, np.ndarray]:
        import numpy as np  # why: start-up time (the services' parsers take add_realtime_arguments from here)

        table = np.asarray(self.rows, dtype=np.int64).reshape(len(self.rows), len(self.columns))
        return {c: table[:, i] for i, c in enumerate(self.columns)}

    def save(self, directory: str | Path, **meta) -> Path:
        import numpy as np  # why: start-up time

        path = Path(directory) / f"timing_{self.role}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, **self.arrays(), dropped=np.int64(self.dropped),
                 **{f"meta_{k}": np.asarray(v) for k, v in meta.items()})
        tmp.replace(path)
        return path


def load_timing(directory: str | Path, role: str) -> dict[str, np.ndarray]:
    import numpy as np  # why: start-up time

    with np.load(Path(directory) / f"timing_{role}.npz") as data:
        return {k: data[k] for k in data.files}


# ------------------------------------------------------------------------------------------ real-time set-up
MCL_CURRENT, MCL_FUTURE = 1, 2
GIL_SWITCH_INTERVAL_S = 0.0005  # a waiting thread has the GIL within this (Python's default: 5 ms)
DEFAULT_FIFO_PRIORITY = 10  # above normal tasks, far below the kernel's own threads (50) and watchdogs (99)
# The bus (local broker, hub) stands for the wire, which no node's CPU can hold: one step above the services, so a
# service busy at its own priority on the broker's CPU (SCHED_FIFO does not pre-empt an equal) cannot delay frames.
BUS_FIFO_PRIORITY = DEFAULT_FIFO_PRIORITY + 1
# With memory locked (MCL_FUTURE) every new thread's stack is faulted in whole when the thread is created, in the
# creating thread: 5.6 ms for the default 8 MiB, 0.5 ms for 512 KiB (measured here with threads alive at once). The
# hub creates two threads per client, so a restarted hub took 50-60 ms to take its four clients back.
LOCKED_THREAD_STACK_BYTES = 1024 * 1024


@dataclass
class RealtimeSetup:
    fifo_priority: int | None = None     # None: SCHED_FIFO not applied
    memory_locked: bool = False
    cpu: int | None = None
    gc_frozen: bool = False
    switch_interval_s: float = 0.005     # the GIL's (sys.setswitchinterval)
    notices: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"SCHED_FIFO {self.fifo_priority}" if self.fifo_priority is not None else "SCHED_OTHER",
                 "memory locked" if self.memory_locked else "memory not locked",
                 f"CPU {self.cpu}" if self.cpu is not None else "any CPU",
                 "gc frozen and off in the loop" if self.gc_frozen else "gc on"]
        return ", ".join(parts)


def realtime_setup(*, fifo_priority: int | None = DEFAULT_FIFO_PRIORITY, lock_memory: bool = True,
                   cpu: int | None = None, freeze_gc: bool = True) -> RealtimeSetup:
    """Apply what is permitted; every refusal becomes a notice, never an error."""
    res = RealtimeSetup()
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            res.cpu = cpu
        except (OSError, ValueError) as exc:
            res.notices.append(f"CPU affinity {cpu} not applied: {exc}")
    if fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
            res.fifo_priority = fifo_priority
        except (OSError, AttributeError) as exc:
            res.notices.append(f"SCHED_FIFO not permitted ({exc}); running SCHED_OTHER with timer slack")
    if lock_memory:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                res.notices.append(f"mlockall not permitted ({os.strerror(err)}); pages may be swapped out")
            else:
                res.memory_locked = True
                threading.stack_size(LOCKED_THREAD_STACK_BYTES)
        except OSError as exc:
            res.notices.append(f"mlockall unavailable: {exc}")
    # A service's other threads (telemetry, calibration, XCP) hold the GIL for up to the switch interval, 5 ms
    # by default, while the loop's thread waits with its frame in hand.
    sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
    res.switch_interval_s = sys.getswitchinterval()
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        res.gc_frozen = True
    return res


class IdleCollector:
    """Runs the young-generation collection where the loop has slack (at most every `every_s`), and a full one
    rarely; with `gc.disable()` the loop's allocations would otherwise never be collected."""

    def __init__(self, *, every_s: float = 1.0, full_every: int = 60, min_slack_ns: int = 4_000_000,
                 enabled: bool = True, oldest: int = 2):
        self.every_ns = int(every_s * 1e9)
        self.full_every = full_every
        self.oldest = oldest   # the generation of every full_every-th collection
        self.min_slack_ns = min_slack_ns
        self.enabled = enabled
        self._next_ns = 0
        self._count = 0
        self.collections = 0

    def maybe(self, slack_ns: int) -> None:
        if not self.enabled or slack_ns < self.min_slack_ns:
            return
        now = time.monotonic_ns()
        if now < self._next_ns:
            return
        self._next_ns = now + self.every_ns
        self._count += 1
        gc.collect(self.oldest if self._count % self.full_every == 0 else 0)
        self.collections += 1


def add_realtime_arguments(parser) -> None:
    """The real-time options of a service (`hil plant serve`, `hil controller run`, `hil up`)."""
    parser.add_argument("--timing-out", metavar="DIR", type=argtypes.output_dir,
                        help="write the per-cycle stage timestamps here at exit (timing_<role>.npz, for hil bench)")
    parser.add_argument("--rt-priority", type=argtypes.number(int, lo=1, hi=98), default=DEFAULT_FIFO_PRIORITY,
                        metavar="P",
                        help=f"real time: SCHED_FIFO priority 1-98 where permitted (default {DEFAULT_FIFO_PRIORITY})")
    parser.add_argument("--no-rt", action="store_true",
                        help="real time: no SCHED_FIFO, mlockall or gc freeze (the plain scheduler)")
    parser.add_argument("--cpu", type=argtypes.number(int, lo=0, hi=(os.cpu_count() or 1) - 1), metavar="N",
                        help="real time: pin the service to CPU N")


def apply_realtime_arguments(args, role: str) -> tuple[RealtimeSetup | None, TimingLog | None, IdleCollector | None]:
    """Set up the process as the options say; prints what was applied and every fallback (one line each)."""
    columns = PLANT_COLUMNS if role == "plant" else CONTROLLER_COLUMNS
    timing = TimingLog(role, columns) if getattr(args, "timing_out", None) else None
    if getattr(args, "no_rt", False):
        return None, timing, None
    if not 1 <= args.rt_priority <= 98:
        raise ValueError(f"--rt-priority {args.rt_priority} not in [1, 98]")
    setup = realtime_setup(fifo_priority=args.rt_priority, cpu=args.cpu)
    for notice in setup.notices:
        print(f"{role}: {notice}", file=sys.stderr, flush=True)
    print(f"{role}: real time: {setup.summary()}", file=sys.stderr, flush=True)
    return setup, timing, IdleCollector()
