"""The timed local bus as the bench sees it: the broker's frame trace (hil.busctl `trace`) of a run, analysed
against the wire model. Pure: numpy and hil.core.canframe on the trace's columns, no socket, no clock.

Definitions (the README's "Bus timing" repeats them):

* **Burst**: a node's contract frames of one cycle, from its first through its status frame (the plant's 7,
  PLANT_STATUS last; the controller's 4, CTRL_STATUS last). **Cycle**: a plant burst and the controller burst
  that answers it: CTRL_STATUS's CycleEcho equal to PLANT_STATUS's CycleCounter, queued after PLANT_STATUS
  ended. A cycle is *complete* when both bursts have all their frames and the answer ended before the plant's
  next burst started.
* **Wire time of a cycle, measured**: per burst, first frame's start of frame to the last frame's end of frame
  (the broker's end-of-frame time, what the clients' records carry) plus the last frame's 3-bit intermission,
  summed over the two bursts. **Model**: the bit times of those frames from their contents,
  hil.core.canframe.frame_length_bits (exact stuffing, intermission included), plus those of any other frame
  that went on the wire inside a burst (none on an idle bus); **worst case**: 135 bits per 8-byte frame
  (can-utils' 55 + 10·8), 11·270 us = 2.97 ms at 500 kbit/s.
* **Wait for the bus** of a frame: queued at its node (the broker read it) to its start of frame.
* **Extra delay** of a contract frame (every one that started in the window, whether its cycle completed or
  not): the time other frames (the load) held the bus while it waited.
  **Bound**: one maximal frame time (135 bits for an 11-bit ID, 160 when the load has 29-bit IDs) per load frame
  ahead of it: ahead in its own node's FIFO (no arbitration reorders one node's queue, and the controller's XCP
  DTOs share its queue), or from another node and of higher priority than the frame then at the head of its
  node's FIFO (it won the arbitration); plus one for the lower-priority frame that may be on the wire when it is
  queued (never pre-empted). A load frame of lower priority than that head can only be that one.
* **Answer on the wire**: PLANT_STATUS's end of frame to CTRL_STATUS's end of frame of a complete cycle.
* **Relay lateness**: when the broker woke and handed a frame on, after its end of frame in the model.
* **Load**: the exact bits of the frames that ended in the window over the bits the window holds.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from hil.core.busload import frame_bits_worst
from hil.core.canframe import INTERMISSION_BITS, MAX_FRAME_BITS, Frame, arbitration_rank, frame_length_bits
from hil.latency import stats_ms

CAN_EFF_FLAG = 0x8000_0000
CAN_RTR_FLAG = 0x4000_0000
XCP_IDS = (0x7E0, 0x7E1)
WIRE_TOLERANCE = 0.02        # --check: a cycle's measured wire time within 2 % of the model
TRACE_TIMES = ("t_queued_ns", "t_start_ns", "t_end_ns", "t_relay_ns")


def frames_of(trace: Mapping) -> list[Frame]:
    """The trace's frames (columns id, dlc, data as hex or bytes) as hil.core.canframe Frames."""
    out = []
    for can_id, dlc, data in zip(trace["id"], trace["dlc"], trace["data"], strict=True):
        can_id, dlc = int(can_id), int(dlc)   # numpy integers from a saved trace
        raw = bytes.fromhex(data) if isinstance(data, str) else bytes(data)
        remote = bool(can_id & CAN_RTR_FLAG)
        out.append(Frame(can_id & 0x1FFF_FFFF, extended=bool(can_id & CAN_EFF_FLAG), remote=remote, dlc=dlc,
                         data=b"" if remote else raw[:dlc]))
    return out


def _bursts(order: np.ndarray, ids: np.ndarray, want: Sequence[int]) -> list[list[int]]:
    """The bursts of the node sending `want` (status last): runs of its frames in start order, each closed by
    the status frame; a run holding other than exactly `want` in order is kept as incomplete (first item -1)."""
    mine, status, out, run = set(want), want[-1], [], []
    for i in order:
        fid = int(ids[i])
        if fid not in mine:
            continue
        run.append(int(i))
        if fid == status:
            ok = [int(ids[k]) for k in run] == list(want)
            out.append(run if ok else [-1, *run])
            run = []
    return out


def _span_ns(run: list[int], t_start, t_end, inter_ns: int) -> int:
    return int(t_end[run[-1]]) - int(t_start[run[0]]) + inter_ns


def _inside_bits(run: list[int], starts_sorted, order, bits, t_start, t_end) -> int:
    """Bits of every frame that started inside the burst's span (its own and any other)."""
    lo = np.searchsorted(starts_sorted, t_start[run[0]], side="left")
    hi = np.searchsorted(starts_sorted, t_end[run[-1]], side="right")
    return int(bits[order[lo:hi]].sum())


def cycles(trace: Mapping, frames: list[Frame], bits: np.ndarray, bit_ns: float, plant_ids: Sequence[int],
           ctrl_ids: Sequence[int], window: tuple[int, int], counter: Callable[[int, bytes], int]) -> dict:
    """The cycles whose PLANT_STATUS started in `window`: wire time measured and modelled, answer on the wire."""
    t_q, t_s, t_e = (np.asarray(trace[k], dtype=np.int64) for k in ("t_queued_ns", "t_start_ns", "t_end_ns"))
    ids = np.asarray([f.can_id for f in frames], dtype=np.int64)
    order = np.argsort(t_s, kind="stable")
    starts_sorted = t_s[order]
    inter_ns = round(INTERMISSION_BITS * bit_ns)
    plant = _bursts(order, ids, plant_ids)
    ctrl = [b for b in _bursts(order, ids, ctrl_ids) if b[0] >= 0]
    by_echo: dict[int, list[list[int]]] = {}
    for b in ctrl:
        by_echo.setdefault(counter(ctrl_ids[-1], frames[b[-1]].data), []).append(b)
    rows, incomplete, unanswered, overlapping = [], 0, 0, 0
    for k, out in enumerate(plant):
        status = out[-1]
        if not window[0] <= t_s[status] <= window[1]:
            continue
        if out[0] < 0:
            incomplete += 1
            continue
        nxt = plant[k + 1] if k + 1 < len(plant) else None
        next_start = None if nxt is None else int(t_s[nxt[1] if nxt[0] < 0 else nxt[0]])
        end_out = int(t_e[status])
        back = next((b for b in by_echo.get(counter(plant_ids[-1], frames[status].data), ())
                     if end_out <= t_q[b[0]] <= end_out + 1_000_000_000), None)
        if back is None:
            unanswered += 1
            continue
        if next_start is not None and t_e[back[-1]] > next_start:
            overlapping += 1
            continue
        rows.append((_span_ns(out, t_s, t_e, inter_ns) + _span_ns(back, t_s, t_e, inter_ns),
                     int(bits[out].sum() + bits[back].sum()),
                     _inside_bits(out, starts_sorted, order, bits, t_s, t_e)
                     + _inside_bits(back, starts_sorted, order, bits, t_s, t_e),
                     int(t_e[back[-1]]) - end_out, out, back, counter(plant_ids[-1], frames[status].data),
                     int(t_s[out[0]])))
    return _cycle_summary(rows, bit_ns, len(plant_ids) + len(ctrl_ids), incomplete, unanswered, overlapping,
                          (t_q, t_s))


def _cycle_summary(rows, bit_ns: float, n_frames: int, incomplete: int, unanswered: int, overlapping: int,
                   times) -> dict:
    measured = np.asarray([r[0] for r in rows], dtype=np.int64)
    own = np.asarray([r[1] for r in rows], dtype=np.float64) * bit_ns
    inside = np.asarray([r[2] for r in rows], dtype=np.float64) * bit_ns
    dev = np.abs(measured - inside) / inside if len(rows) else np.zeros(0)
    t_q, t_s = times
    waits = {"plant": [], "controller": []}
    for r in rows:
        waits["plant"] += [int(t_s[i] - t_q[i]) for i in r[4]]
        waits["controller"] += [int(t_s[i] - t_q[i]) for i in r[5]]
    per_cycle = {"cycle": [r[6] for r in rows], "plant_first_start_ns": [r[7] for r in rows],
                 "wire_ns": measured.tolist(), "model_exact_ns": np.round(own).astype(np.int64).tolist(),
                 "model_inside_ns": np.round(inside).astype(np.int64).tolist(),
                 "answer_on_wire_ns": [r[3] for r in rows],
                 "plant_wait_max_ns": [max(int(t_s[i] - t_q[i]) for i in r[4]) for r in rows],
                 "controller_wait_max_ns": [max(int(t_s[i] - t_q[i]) for i in r[5]) for r in rows]}
    return {
        "per_cycle": per_cycle,
        "complete": len(rows), "incomplete": incomplete, "unanswered_on_wire": unanswered,
        "answer_overlapping_next": overlapping,
        "wire_ms": stats_ms(measured), "model_exact_ms": stats_ms(np.round(own)),
        "model_inside_ms": stats_ms(np.round(inside)),
        "worst_case_ms": round(n_frames * frame_bits_worst(8) * bit_ns / 1e6, 6),
        "max_rel_deviation": round(float(dev.max()), 6) if len(dev) else None,
        "cycles_beyond_tolerance": int(np.count_nonzero(dev > WIRE_TOLERANCE)),
        "measured_equals_model_cycles": int(np.count_nonzero(measured == np.round(inside))),
        "wait_ms": {k: stats_ms(v) for k, v in waits.items()},
        "answer_on_wire_ms": stats_ms([r[3] for r in rows]),
    }


def extra_delay(trace: Mapping, frames: list[Frame], bits: np.ndarray, bit_ns: float, contract: Sequence[int],
                load_mask: np.ndarray) -> dict:
    """Per contract frame (indices `contract`), the time load frames held the bus while it waited, and the
    bound (module docstring); the worst frame and how many exceeded their bound."""
    t_q, t_s = (np.asarray(trace[k], dtype=np.int64) for k in ("t_queued_ns", "t_start_ns"))
    node = np.asarray(trace["node"])
    dur = np.round(bits * bit_ns).astype(np.int64)
    load = np.nonzero(load_mask)[0]
    load = load[np.argsort(t_s[load], kind="stable")]
    l_start, l_end = t_s[load], t_s[load] + dur[load]
    ranks = np.asarray([arbitration_rank(f) for f in frames], dtype=np.int64)
    by_node = {}   # per node its frames in start order: the head of its FIFO at t is its next frame to start
    for name in set(node.tolist()):
        mine = np.nonzero(node == name)[0]
        mine = mine[np.argsort(t_s[mine], kind="stable")]
        by_node[name] = (t_s[mine], ranks[mine])
    extended = any(frames[i].extended for i in load)
    c_max_ns = round((MAX_FRAME_BITS if extended else frame_bits_worst(8)) * bit_ns)
    worst = {"extra_ns": 0, "bound_ns": c_max_ns, "higher": 0, "fifo": 0, "lower": 0, "frame": None}
    over, extras, most_lower, most_fifo = 0, [], 0, 0
    hi_of_start = np.searchsorted(l_start, t_s[list(contract)], side="left") if len(contract) else []
    for i, hi in zip(contract, hi_of_start, strict=True):
        q, s = int(t_q[i]), int(t_s[i])
        k = hi - 1
        extra = higher = fifo = lower = 0
        while k >= 0 and l_end[k] > q:   # load frames started before i, back to its queueing (none overlap)
            a, b = max(int(l_start[k]), q), min(int(l_end[k]), s)
            if b > a:
                extra += b - a
                j = load[k]
                starts, head_ranks = by_node[node[i]]
                if node[j] == node[i]:
                    fifo += 1
                elif ranks[j] < head_ranks[np.searchsorted(starts, l_start[k], side="right")]:
                    higher += 1
                else:
                    lower += 1
            k -= 1
        bound = (higher + fifo + 1) * c_max_ns
        extras.append(extra)
        most_lower, most_fifo = max(most_lower, lower), max(most_fifo, fifo)
        over += extra > bound
        if extra > worst["extra_ns"]:
            worst = {"extra_ns": extra, "bound_ns": bound, "higher": higher, "fifo": fifo, "lower": lower,
                     "frame": f"0x{frames[i].can_id:03X}"}
    return {"frames": len(extras), "extra_ms": stats_ms(extras), "max_frame_us": round(c_max_ns / 1e3, 3),
            "worst_extra_us": round(worst["extra_ns"] / 1e3, 3), "worst_bound_us": round(worst["bound_ns"] / 1e3, 3),
            "worst_higher_ahead": worst["higher"], "worst_fifo_ahead": worst["fifo"],
            "worst_lower_ahead": worst["lower"], "worst_frame": worst["frame"], "over_bound": int(over),
            "most_lower_ahead": most_lower, "most_fifo_ahead": most_fifo, "load_frames": len(load)}


def load_by_source(ids: np.ndarray, bits: np.ndarray, t_end: np.ndarray, contract_ids: Sequence[int],
                   window: tuple[int, int], bit_ns: float) -> dict:
    """Exact load (%) of the frames that ended in the window: the contract, XCP (commands, responses, DAQ) and
    the rest."""
    sel = (t_end >= window[0]) & (t_end <= window[1])
    span_bits = (window[1] - window[0]) / bit_ns
    is_contract = np.isin(ids, list(contract_ids))
    is_xcp = np.isin(ids, list(XCP_IDS))
    parts = {"contract": is_contract, "xcp": is_xcp, "other": ~is_contract & ~is_xcp}
    out = {k: round(100.0 * float(bits[sel & m].sum()) / span_bits, 4) if span_bits > 0 else 0.0
           for k, m in parts.items()}
    out["total"] = round(sum(out.values()), 4)
    return out


def analyse(trace: Mapping, bitrate_bps: int, plant_ids: Sequence[int], ctrl_ids: Sequence[int],
            window: tuple[int, int], counter: Callable[[int, bytes], int]) -> dict:
    """One run's trace: cycles, waits, extra delay under load, relay lateness and load (module docstring)."""
    frames = frames_of(trace)
    bit_ns = 1e9 / bitrate_bps
    bits = np.asarray([frame_length_bits(f) for f in frames], dtype=np.int64)
    ids = np.asarray([f.can_id for f in frames], dtype=np.int64)
    t_end = np.asarray(trace["t_end_ns"], dtype=np.int64)
    cyc = cycles(trace, frames, bits, bit_ns, plant_ids, ctrl_ids, window, counter)
    contract_ids = (*plant_ids, *ctrl_ids)
    t_start = np.asarray(trace["t_start_ns"], dtype=np.int64)
    is_contract = np.isin(ids, list(contract_ids))
    contract = np.nonzero(is_contract & (t_start >= window[0]) & (t_start <= window[1]))[0].tolist()
    extra = extra_delay(trace, frames, bits, bit_ns, contract, ~is_contract)
    in_window = (t_end >= window[0]) & (t_end <= window[1])
    relay = np.asarray(trace["t_relay_ns"], dtype=np.int64)[in_window] - t_end[in_window]
    return {"bitrate_bps": bitrate_bps, "bit_ns": bit_ns, "frames": int(in_window.sum()),
            "trace_lost": int(trace.get("lost", 0)), "cycles": cyc, "extra_delay": extra,
            "relay_lateness_ms": stats_ms(relay),
            "load_pct": load_by_source(ids, bits, t_end, contract_ids, window, bit_ns)}


def wire_check(wire: Mapping | None) -> dict | None:
    """The --check on the timed bus: every complete cycle's measured wire time within 2 % of the model."""
    if wire is None:
        return None
    c = wire["cycles"]
    dev = c["max_rel_deviation"]
    return {"name": "cycle wire time within 2 % of the model", "value": None if dev is None else round(100 * dev, 4),
            "limit": 100 * WIRE_TOLERANCE, "unit": "%", "passed": dev is not None and dev <= WIRE_TOLERANCE,
            "note": f"{c['complete']} complete cycles; {c['cycles_beyond_tolerance']} beyond"}
