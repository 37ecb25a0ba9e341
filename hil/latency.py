"""Latency and jitter analysis of a real-time run, for `hil bench`: pure numpy on the stage timestamps of
`hil.timing` (one row per cycle, `time.monotonic_ns` on one host), no processes, no clock, no bus.

Definitions (the README's "Timing" section repeats them):

* **Wake-up lateness** of plant cycle k: `wake_ns - deadline_ns`, how late the rate keeper returned after the
  absolute deadline. The reference's lateness is the same quantity for cyclictest's (or the Python reference
  loop's) `clock_nanosleep` on a 10 ms absolute schedule.
* **Period** of the plant: the difference of consecutive wake-ups; **period error** = period - 10 ms;
  **overrun**: a period late by more than one whole period (period error > 10 ms); **skipped deadlines**: the
  periods the rate keeper dropped after a stall (consecutive deadlines more than one period apart).
  std/period is the population standard deviation of the periods over the nominal 10 ms (openpilot's form).
* **Stall**: a wake-up more than `STALL_NS` (5 ms) late. cyclictest, like our rate keeper past three periods,
  skips the periods a stall swallowed, so one reference stall is one sample; for the plant, whose rate keeper
  catches up to three periods in a burst, consecutive late cycles count as one stall *event*.
* **Join**: the answer to plant cycle k is the controller row that reacted to it: not a deadline row, its
  cycle equal to k modulo 65536 (the 16-bit counter on the bus) and its PLANT_STATUS receipt within
  [plant TX - half a period, plant TX + `JOIN_WINDOW_NS`] (the plant restarts its counter at every run, so
  the cycle alone is ambiguous over a long session). Each plant cycle of the window is exactly one of
  - *answered*: the plant received that answer (`cmd_rx_ns` >= 0) and it is the reaction row's, so the
    cycle enters the breakdown;
  - *answered on held inputs*: the plant's receipt came from a deadline row (the controller's timer ran
    the cycle on held inputs before the sensor frames arrived), left out of the breakdown;
  - *late*: the controller answered, but not before the plant's next deadline (`cmd_rx_ns` = -1);
  - *missing*: no controller row reacted to it at all.
  *unanswered* = late + missing.
* **End-to-end latency** of an answered cycle: plant sensor TX (after its burst left) -> the plant's receipt
  of the CTRL_STATUS answering it, split at the controller's stamps into
  transport out (plant TX -> controller RX of PLANT_STATUS), queue/decode (RX -> compute start: the service's
  dispatch and lock; the decoding of PLANT_STATUS itself runs inside the node step), compute (start -> end:
  node step, control law and the encoding of the four answer frames), encode/send (end -> controller TX:
  the send of the burst) and transport back (controller TX -> plant receipt). The five parts telescope, so
  they sum to the total for every cycle exactly (integer ns); the means add up as well, percentiles do not.
  The answered cycles' latency is censored at the plant's next deadline (about 9.5 ms after its TX), so the
  summary also gives the p99 over every plant cycle with the cycles lacking a timely reaction counted beyond
  it (`p99_all_cycles_ms`, None when the p99 falls on one of them).
* **Percentiles** are nearest-rank: p(q) is the ceil(q*n)-th smallest value.
* **Bus load**: frames x (55 + 10*8) bits (worst-case stuffing, can-utils' formula, `hil.core.busload`) over
  the window at the bus's bit rate (500 kbit/s for a bus without one). On the timed local bus the broker's
  trace gives the exact figures, and the wire time, waits and extra delays: rig.bench.wire.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping

import numpy as np

from hil.core.busload import frame_bits_nominal, frame_bits_worst
from hil.core.types import CtrlMode, FaultFlags

NOMINAL_PERIOD_NS = 10_000_000
STALL_NS = 5_000_000                 # a wake-up later than this is a stall
JOIN_WINDOW_NS = 1_000_000_000       # a reaction row must receive the plant's cycle within this after its TX
INPUTS_HELD = int(FaultFlags.INPUTS_HELD)
DEGRADED = int(CtrlMode.DEGRADED)
BITRATE_BPS = 500_000
FRAME_BYTES = 8

# ------------------------------------------------------------------------------------ `hil bench --check`
MEAN_PERIOD_TOLERANCE = 0.01         # mean plant period within 1 % of 10 ms
STD_OVER_PERIOD_MAX = 0.10           # std of the plant period / 10 ms
E2E_P99_MAX_NS = 3_000_000           # end-to-end latency p99 (on a timed bus, plus the contract's wire time)
LATENESS_RATIO_MAX = 2.0             # our p99 wake-up lateness <= 2x the reference's p99 ...
LATENESS_FLOOR_NS = 500_000          # ... or 0.5 ms, whichever is larger
# degraded controller cycles, and late or unanswered plant cycles, <= the reference's stall count in the same run
BREAKDOWN_TOLERANCE = 0.05           # the parts sum to the total within 5 % (the test checks it)

PARTS = ("transport_out", "queue_decode", "compute", "encode_send", "transport_back")
PART_LABELS = {"transport_out": "transport out (plant TX -> ctrl RX)",
               "queue_decode": "queue/decode (ctrl RX -> start)",
               "compute": "compute (start -> end)",
               "encode_send": "encode/send (end -> ctrl TX)",
               "transport_back": "transport back (ctrl TX -> plant RX)"}

ANSWERED, ANSWERED_ON_HELD, LATE, MISSING = 0, 1, 2, 3
STATUS_NAMES = ("answered", "answered_on_held", "late", "missing")

# Histogram bins for wake-up lateness: [0, 1 us), then 4 per decade from 1 us to 1 s, the last bin open.
HIST_LEFT_EDGES_US = (0.0, *(round(10 ** (k / 4), 3) for k in range(25)))


# ------------------------------------------------------------------------------------------------ statistics
def percentile_sorted(sorted_values: np.ndarray, q: float):
    """Nearest-rank percentile of an ascending array: the ceil(q*n)-th smallest value (q in [0, 1])."""
    n = len(sorted_values)
    if n == 0:
        raise ValueError("no values")
    rank = min(max(math.ceil(q * n - 1e-9), 1), n)
    return sorted_values[rank - 1]


def stats_ms(values_ns: Iterable | np.ndarray) -> dict:
    """n, mean, std, min, p50, p99, p99.9 and max of a set of ns values, in ms (None where there are none)."""
    v = np.sort(np.asarray(values_ns, dtype=np.int64).ravel())
    if len(v) == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "p50": None, "p99": None, "p999": None,
                "max": None}

    def ms(x) -> float:
        return round(float(x) / 1e6, 6)

    return {"n": len(v), "mean": ms(v.mean()), "std": ms(v.std()), "min": ms(v[0]),
            "p50": ms(percentile_sorted(v, 0.50)), "p99": ms(percentile_sorted(v, 0.99)),
            "p999": ms(percentile_sorted(v, 0.999)), "max": ms(v[-1])}


def histogram(values_ns: np.ndarray, left_edges_us: Iterable[float] = HIST_LEFT_EDGES_US) -> dict:
    """Counts per bin [edge_i, edge_i+1) in us, the last bin open; values below the first edge go in the first
    bin. The counts sum to the number of values."""
    edges = np.asarray(tuple(left_edges_us), dtype=float)
    v = np.asarray(values_ns, dtype=float).ravel() / 1e3
    idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 1)
    counts = np.bincount(idx, minlength=len(edges))
    return {"left_edges_us": [float(e) for e in edges], "counts": [int(c) for c in counts]}


def stall_events(late_mask: np.ndarray) -> int:
    """Runs of consecutive True (one stall event each)."""
    m = np.asarray(late_mask, dtype=bool)
    if len(m) == 0:
        return 0
    return int(m[0]) + int(np.count_nonzero(m[1:] & ~m[:-1]))


def _window_mask(t_ns: np.ndarray, window: tuple[int, int] | None) -> np.ndarray:
    if window is None:
        return np.ones(len(t_ns), dtype=bool)
    return (t_ns >= window[0]) & (t_ns <= window[1])


# ------------------------------------------------------------------------------------------------- the plant
def plant_jitter(plant: Mapping[str, np.ndarray], window: tuple[int, int] | None = None,
                 period_ns: int = NOMINAL_PERIOD_NS) -> dict:
    """Wake-up lateness and period of the plant cycles whose wake-up lies in `window` (ns, inclusive)."""
    sel = _window_mask(plant["wake_ns"], window)
    wake = plant["wake_ns"][sel].astype(np.int64)
    deadline = plant["deadline_ns"][sel].astype(np.int64)
    lateness = wake - deadline
    periods = np.diff(wake)
    error = periods - period_ns
    skipped = np.clip(np.diff(deadline) // period_ns - 1, 0, None) if len(deadline) > 1 else np.zeros(0)
    mean_period = float(periods.mean()) if len(periods) else None
    std_period = float(periods.std()) if len(periods) else None
    return {
        "cycles": int(sel.sum()),
        "periods": len(periods),
        "lateness_ms": stats_ms(lateness),
        "period_ms": stats_ms(periods),
        "period_error_ms": stats_ms(error),
        "period_abs_error_ms": stats_ms(np.abs(error)),
        "mean_period_ms": None if mean_period is None else round(mean_period / 1e6, 6),
        "mean_period_error_pct": None if mean_period is None else round(100 * (mean_period - period_ns) / period_ns, 4),
        "std_period_ms": None if std_period is None else round(std_period / 1e6, 6),
        "std_over_period": None if std_period is None else round(std_period / period_ns, 6),
        "overruns": int(np.count_nonzero(error > period_ns)),
        "skipped_deadlines": int(skipped.sum()),
        "stall_samples": int(np.count_nonzero(lateness > STALL_NS)),
        "stall_events": stall_events(lateness > STALL_NS),
        "lateness_histogram": histogram(lateness),
    }


# -------------------------------------------------------------------------------------------- the controller
def controller_jitter(ctrl: Mapping[str, np.ndarray], window: tuple[int, int] | None = None) -> dict:
    """Answer period, compute time and the cycle kinds of the controller rows whose TX lies in `window`."""
    sel = _window_mask(ctrl["tx_ns"], window)
    tx = ctrl["tx_ns"][sel].astype(np.int64)
    deadline = ctrl["deadline"][sel].astype(bool)
    flags = ctrl["flags"][sel].astype(np.int64)
    mode = ctrl["mode"][sel].astype(np.int64)
    compute = (ctrl["end_ns"][sel] - ctrl["start_ns"][sel]).astype(np.int64)
    return {
        "rows": int(sel.sum()),
        "reaction_cycles": int(np.count_nonzero(~deadline)),
        "deadline_cycles": int(np.count_nonzero(deadline)),
        "held_cycles": int(np.count_nonzero(flags & INPUTS_HELD)),
        "degraded_cycles": int(np.count_nonzero(mode == DEGRADED)),
        "answer_period_ms": stats_ms(np.diff(tx)),
        "compute_ms": stats_ms(compute),
        "compute_reaction_ms": stats_ms(compute[~deadline]),
    }


# ---------------------------------------------------------------------------------------------------- join
def _rows_by_cycle(cycles: np.ndarray, keep: np.ndarray) -> dict[int, np.ndarray]:
    idx = np.nonzero(keep)[0]
    keys = cycles[idx] % 65536
    order = np.argsort(keys, kind="stable")
    idx, keys = idx[order], keys[order]
    cuts = np.nonzero(np.diff(keys))[0] + 1
    return {int(k[0]): i for k, i in zip(np.split(keys, cuts), np.split(idx, cuts), strict=True) if len(i)}


def join_cycles(plant: Mapping[str, np.ndarray], ctrl: Mapping[str, np.ndarray],
                period_ns: int = NOMINAL_PERIOD_NS) -> tuple[np.ndarray, np.ndarray]:
    """(status, controller row) per plant row: status one of ANSWERED, ANSWERED_ON_HELD, LATE, MISSING; the
    controller row of the reaction to that cycle, -1 where there is none (see the module docstring)."""
    n = len(plant["cycle"])
    status = np.full(n, MISSING, dtype=np.int8)
    match = np.full(n, -1, dtype=np.int64)
    deadline = ctrl["deadline"].astype(bool)
    reactions = _rows_by_cycle(ctrl["cycle"].astype(np.int64), ~deadline)
    timer_rows = _rows_by_cycle(ctrl["cycle"].astype(np.int64), deadline)
    c_rx, c_tx = ctrl["rx_ns"], ctrl["tx_ns"]
    for i in range(n):
        key = int(plant["cycle"][i]) % 65536
        p_tx, p_cmd = int(plant["tx_ns"][i]), int(plant["cmd_rx_ns"][i])
        cand = reactions.get(key)
        j = -1
        if cand is not None:
            rx = c_rx[cand]
            ok = cand[(rx >= p_tx - period_ns // 2) & (rx <= p_tx + JOIN_WINDOW_NS)]
            if len(ok):
                j = int(ok[np.argmin(c_rx[ok])])
        match[i] = j
        if p_cmd < 0:
            status[i] = LATE if j >= 0 else MISSING
            continue
        held = timer_rows.get(key)
        on_held = False
        if held is not None:
            t = c_tx[held]
            on_held = bool(np.any((t >= p_tx - period_ns) & (t <= p_cmd)))
        if j >= 0 and (c_tx[j] <= p_cmd or not on_held):
            status[i] = ANSWERED
        elif on_held:
            status[i] = ANSWERED_ON_HELD
        else:  # an answer arrived, but no controller row explains it (cannot happen with complete logs)
            status[i] = MISSING
    return status, match


def breakdown_parts(plant: Mapping[str, np.ndarray], ctrl: Mapping[str, np.ndarray], plant_rows: np.ndarray,
                    ctrl_rows: np.ndarray) -> dict[str, np.ndarray]:
    """The five parts and the total (ns) of the given joined (plant row, controller row) pairs."""
    p_tx = plant["tx_ns"][plant_rows].astype(np.int64)
    p_rx = plant["cmd_rx_ns"][plant_rows].astype(np.int64)
    c = {k: ctrl[k][ctrl_rows].astype(np.int64) for k in ("rx_ns", "start_ns", "end_ns", "tx_ns")}
    return {"transport_out": c["rx_ns"] - p_tx, "queue_decode": c["start_ns"] - c["rx_ns"],
            "compute": c["end_ns"] - c["start_ns"], "encode_send": c["tx_ns"] - c["end_ns"],
            "transport_back": p_rx - c["tx_ns"], "total": p_rx - p_tx}


def end_to_end(plant: Mapping[str, np.ndarray], ctrl: Mapping[str, np.ndarray],
               window: tuple[int, int] | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Sensor TX -> command RX at the plant for the plant cycles whose wake-up lies in `window`, with the
    breakdown; returns (summary, per-cycle parts in ns of the answered cycles)."""
    status, match = join_cycles(plant, ctrl)
    sel = _window_mask(plant["wake_ns"], window)
    st = status[sel]
    rows = np.nonzero(sel)[0]
    answered = rows[st == ANSWERED]
    parts = breakdown_parts(plant, ctrl, answered, match[answered])
    total = parts["total"]
    residual = total - sum(parts[p] for p in PARTS)
    mean_total = float(total.mean()) if len(total) else None
    sum_of_means = float(sum(parts[p].mean() for p in PARTS)) if len(total) else None
    counts = {name: int(np.count_nonzero(st == code)) for code, name in enumerate(STATUS_NAMES)}
    # The answered cycles' distribution is censored at the plant's next deadline (a later answer is "late"), so
    # the p99 over every plant cycle counts the cycles without a timely reaction as beyond it (None: the p99
    # falls on one of them).
    every = np.full(len(st), np.iinfo(np.int64).max, dtype=np.int64)
    every[st == ANSWERED] = total
    p99_all = None
    if len(every):
        v = percentile_sorted(np.sort(every), 0.99)
        p99_all = None if v == np.iinfo(np.int64).max else round(float(v) / 1e6, 6)
    summary = {
        "plant_cycles": int(sel.sum()),
        **counts,
        "unanswered": counts["late"] + counts["missing"],
        "total_ms": stats_ms(total),
        "p99_all_cycles_ms": p99_all,
        "parts_ms": {p: stats_ms(parts[p]) for p in PARTS},
        "mean_total_ms": None if mean_total is None else round(mean_total / 1e6, 6),
        "sum_of_part_means_ms": None if sum_of_means is None else round(sum_of_means / 1e6, 6),
        "max_abs_residual_ns": int(np.abs(residual).max()) if len(residual) else 0,
        "breakdown_rel_error": (None if not mean_total else round(abs(sum_of_means - mean_total) / mean_total, 9)),
        "negative_part_cycles": int(np.count_nonzero(np.any(np.stack([parts[p] for p in PARTS]) < 0, axis=0)))
        if len(total) else 0,
        "total_histogram": histogram(total),
    }
    return summary, parts


# ------------------------------------------------------------------------------------------------ reference
def reference_summary(lateness_ns: np.ndarray, kind: str) -> dict:
    """The reference loop's wake-up lateness (one value per sample, in order)."""
    lat = np.asarray(lateness_ns, dtype=np.int64)
    return {
        "kind": kind,
        "samples": len(lat),
        "lateness_ms": stats_ms(lat),
        "stall_threshold_ms": STALL_NS / 1e6,
        "stalls": int(np.count_nonzero(lat > STALL_NS)),
        "stall_definition": f"samples woken more than {STALL_NS / 1e6:g} ms late (a stall's swallowed periods "
                            "are skipped, so one stall is one sample)",
        "lateness_histogram": histogram(lat),
    }


_VERBOSE_LINE = re.compile(r"^\s*(\d+):\s*(\d+):\s*(-?\d+)\s*$")


def parse_cyclictest_verbose(text: str, thread: int = 0) -> np.ndarray:
    """cyclictest -v output (`thread: count: value` lines) -> the thread's values in sample order."""
    values = {}
    for line in text.splitlines():
        m = _VERBOSE_LINE.match(line)
        if m and int(m.group(1)) == thread:
            values[int(m.group(2))] = int(m.group(3))
    return np.asarray([values[k] for k in sorted(values)], dtype=np.int64)


def cyclictest_histogram(report: Mapping, thread: int = 0) -> dict:
    """The histogram of cyclictest's --json report (1 us buckets up to -h; the rest is overflow)."""
    t = report["thread"][str(thread)]
    hist = {int(k): int(v) for k, v in t.get("histogram", {}).items()}
    total = sum(hist.values())
    return {"cycles": int(t["cycles"]), "min_us": int(t["min"]), "max_us": int(t["max"]), "avg_us": float(t["avg"]),
            "histogram_total": total, "overflows": int(t["cycles"]) - total,
            "over_stall_threshold": sum(v for k, v in hist.items() if k * 1000 > STALL_NS) + int(t["cycles"]) - total}


def machine_stalls(report: Mapping, interval_us: int) -> dict:
    """The stall sampler's --json report (cyclictest, one pinned thread per CPU): its stalls per CPU and in all."""
    threads = sorted(report["thread"], key=int)
    per_cpu = [cyclictest_histogram(report, int(k))["over_stall_threshold"] for k in threads]
    return {"interval_ms": interval_us / 1000, "cpus": [report["thread"][k].get("cpu") for k in threads],
            "per_cpu": per_cpu, "stalls": sum(per_cpu),
            "definition": f"wake-ups more than {STALL_NS / 1e6:g} ms late of a cyclictest thread on each CPU every "
                          f"{interval_us / 1000:g} ms, above the services and the bus in priority"}


def stall_bound(reference: Mapping) -> int:
    """What the loop's late cycles are held to: the machine's stalls where the sampler ran, else the reference's."""
    sampled = reference.get("machine_stalls")
    return int(sampled["stalls"]) if sampled else int(reference["stalls"])


# --------------------------------------------------------------------------------------------- bus load, CAN
def bus_load(frames: Mapping[str, int], duration_s: float, bitrate_bps: int = BITRATE_BPS,
             n_bytes: int = FRAME_BYTES) -> dict:
    """Worst-case load of the counted frames (all `n_bytes` long) over `duration_s`, per source and in total."""
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    bits = frame_bits_worst(n_bytes)
    per = {k: round(100.0 * v * bits / (bitrate_bps * duration_s), 4) for k, v in frames.items()}
    return {"bitrate_bps": bitrate_bps, "bits_per_frame": bits, "duration_s": round(duration_s, 6),
            "frames": dict(frames), "load_pct": per, "total_pct": round(sum(per.values()), 4)}


def can_arbitration(our_ids: Iterable[int], n_out: int, n_back: int, other_ids: Iterable[int] = (),
                    bitrate_bps: int = BITRATE_BPS, n_bytes: int = FRAME_BYTES) -> dict:
    """What a real CAN bus adds to one cycle's round trip that vcan and the hub do not have (no wire time, no
    arbitration), by CAN response-time analysis (Tindell; Davis et al. 2007) for a burst queued at once:

        R = B + I + n*C    C = (55 + 10*8) bit / 500 kbit/s = 270 us (worst-case stuffing; 222 us unstuffed)
                           B = C when any lower-priority frame (other traffic) can be in transmission, else 0
                           I = sum over higher-priority other frames of ceil((w + tau)/T_k)*C_k

    per direction (n = 7 frames out, the plant's burst ending with PLANT_STATUS; n = 4 back). When every other
    ID is above ours (the flood uses 0x700-0x7DF) I = 0, so the other traffic adds at most one blocking frame
    per direction: 2*C = 540 us per round trip; the bursts' own wire time (n_out + n_back)*C is there even on
    an idle bus."""
    ours = sorted(set(our_ids))
    others = sorted(set(other_ids))
    c_ns = frame_bits_worst(n_bytes) * 1e9 / bitrate_bps
    c_nom_ns = frame_bits_nominal(n_bytes) * 1e9 / bitrate_bps
    lower = [i for i in others if i > min(ours)] if ours else []
    higher = [i for i in others if ours and i < max(ours)]
    blocking = c_ns if lower else 0.0
    out_ns = blocking + n_out * c_ns
    back_ns = blocking + n_back * c_ns
    return {
        "frame_time_us": round(c_ns / 1e3, 3), "frame_time_unstuffed_us": round(c_nom_ns / 1e3, 3),
        "other_ids": [f"0x{others[0]:03X}-0x{others[-1]:03X}"] if others else [],
        "higher_priority_other_ids": len(higher),
        "blocking_us": round(blocking / 1e3, 3),
        "out_us": round(out_ns / 1e3, 3), "back_us": round(back_ns / 1e3, 3),
        "wire_time_us": round((n_out + n_back) * c_ns / 1e3, 3),
        "added_by_other_traffic_us": round(2 * blocking / 1e3, 3),
        "round_trip_added_us": round((out_ns + back_ns) / 1e3, 3),
        "formula": f"R = B + I + n*C per direction; C = (55+10*8) bit / {bitrate_bps / 1000:g} kbit/s = "
                   f"{c_ns / 1e3:g} us; B = C if a lower-priority frame may be on the wire, else 0; I = 0 (no other "
                   "ID is numerically below ours, i.e. of higher priority)"
                   if not higher else "R = B + I + n*C; I > 0: other traffic has IDs of higher priority than ours",
    }


# ---------------------------------------------------------------------------------------------------- checks
def lateness_limit_ns(reference_p99_ns: float) -> tuple[float, str]:
    """The --check limit on our p99 wake-up lateness and a note when the floor applies."""
    double = LATENESS_RATIO_MAX * reference_p99_ns
    if double >= LATENESS_FLOOR_NS:
        return double, ""
    return float(LATENESS_FLOOR_NS), (
        f"2x the reference p99 ({double / 1e6:.3f} ms) is below the {LATENESS_FLOOR_NS / 1e6:g} ms floor: a C "
        "loop's wake-up is not a fair bar for a Python service sharing 2 cores with its peer, the broker and the "
        "reference itself, so the floor applies")


def run_checks(plant: Mapping, ctrl: Mapping, e2e: Mapping, reference: Mapping, wire_allowance_ns: int = 0,
               ) -> list[dict]:
    """The --check thresholds on one run's summaries (plant_jitter, controller_jitter, end_to_end,
    reference_summary); each check says its value, its limit and whether it passed. `wire_allowance_ns`: what
    the bus's wire adds to the end-to-end limit (a timed bus: the contract's frames at their worst case)."""
    out = []

    def add(name, value, limit, passed, unit, note=""):
        out.append({"name": name, "value": value, "limit": limit, "unit": unit, "passed": bool(passed),
                    "note": note})

    mean = plant.get("mean_period_ms")
    err = None if mean is None else abs(mean - NOMINAL_PERIOD_NS / 1e6) / (NOMINAL_PERIOD_NS / 1e6)
    add("mean plant period within 1 % of 10 ms", mean, f"10 ms +- {MEAN_PERIOD_TOLERANCE:.0%}",
        err is not None and err <= MEAN_PERIOD_TOLERANCE, "ms")
    sop = plant.get("std_over_period")
    add("plant period std/period", sop, STD_OVER_PERIOD_MAX, sop is not None and sop <= STD_OVER_PERIOD_MAX, "")
    p99 = e2e["total_ms"]["p99"]
    untimely = e2e["plant_cycles"] - e2e["answered"] if "plant_cycles" in e2e else 0
    note = ""
    if untimely:
        note = (f"{untimely} of {e2e['plant_cycles']} plant cycles ({100 * untimely / e2e['plant_cycles']:.2f} %) "
                "had no reaction before the plant's next deadline and are not in this p99 (the answered cycles' "
                "latency is censored there); over every cycle the p99 is "
                + ("beyond the deadline" if e2e.get("p99_all_cycles_ms") is None
                   else f"{e2e['p99_all_cycles_ms']:.3f} ms"))
    e2e_limit_ms = (E2E_P99_MAX_NS + wire_allowance_ns) / 1e6
    if wire_allowance_ns:
        note = (f"the limit is {E2E_P99_MAX_NS / 1e6:g} ms plus the contract frames' worst-case wire time, "
                f"{wire_allowance_ns / 1e6:g} ms. " + note).strip()
    add("end-to-end latency p99", p99, round(e2e_limit_ms, 6), p99 is not None and p99 <= e2e_limit_ms, "ms", note)
    bound = stall_bound(reference)
    add("degraded controller cycles <= reference stalls", ctrl["degraded_cycles"], bound,
        ctrl["degraded_cycles"] <= bound, "cycles")
    add("late or unanswered plant cycles <= reference stalls", e2e["unanswered"], bound,
        e2e["unanswered"] <= bound, "cycles")
    ours, ref = plant["lateness_ms"]["p99"], reference["lateness_ms"]["p99"]
    if ours is None or ref is None:
        add("wake-up lateness p99 <= max(2x reference p99, 0.5 ms)", ours, None, False, "ms", "no samples")
    else:
        limit_ns, note = lateness_limit_ns(ref * 1e6)
        add("wake-up lateness p99 <= max(2x reference p99, 0.5 ms)", ours, round(limit_ns / 1e6, 6),
            ours * 1e6 <= limit_ns, "ms", note)
    return out


def ratios(ours_ms: Mapping, reference_ms: Mapping) -> dict:
    """ours / reference per statistic (p50, p99, p99.9, max); None where the reference is 0 or missing."""
    out = {}
    for k in ("p50", "p99", "p999", "max"):
        a, b = ours_ms.get(k), reference_ms.get(k)
        out[k] = None if a is None or not b else round(a / b, 4)
    return out
