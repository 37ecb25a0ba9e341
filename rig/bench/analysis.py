"""The bench's analysis of each run (the definitions are hil.latency's) and the report document."""

from __future__ import annotations

import json
import os
import platform
from datetime import datetime
from pathlib import Path

import numpy as np

from hil import latency as L
from hil.contract import load_codec
from hil.timing import load_timing
from rig.bench import wire
from rig.bench.plan import BITRATE_BPS, FLOOD_IDS, INTERVAL_US, STALL_SAMPLER_US, RunSpec, Settings

NO_WIRE_TIME = ("vcan and the hub have no wire time (nor the local bus at --bitrate 0): a frame is delivered as soon "
                "as the software passes it on, so these figures hold for a bus with no wire time; --bus local gives "
                "the bit-timed bus (at its default --bitrate 500000), where vcan exists too")


def save_trace(trace: dict, path: Path) -> None:
    """The broker's frame trace of a run (hil.busctl `trace`) as arrays: times, id, dlc, data (n x 8), node."""
    n = len(trace["id"])
    data = np.zeros((n, 8), dtype=np.uint8)
    for i, h in enumerate(trace["data"]):
        raw = bytes.fromhex(h)
        data[i, :len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    np.savez_compressed(path, **{k: np.asarray(trace[k], dtype=np.int64) for k in wire.TRACE_TIMES},
                        id=np.asarray(trace["id"], dtype=np.int64), dlc=np.asarray(trace["dlc"], dtype=np.int64),
                        data=data, node=np.asarray(trace["node"], dtype=str), lost=np.int64(trace.get("lost", 0)))


def write_columns(columns: dict, path: Path) -> None:
    """Equal-length columns as a CSV file with a header line."""
    names = list(columns)
    lines = [",".join(names)] + [",".join(str(v) for v in row) for row in zip(*columns.values(), strict=True)]
    path.write_text("\n".join(lines) + "\n")


def load_trace(path: Path) -> dict:
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["data"] = [bytes(row) for row in out["data"]]
    out["lost"] = int(out["lost"])
    return out


def _status_counter(codec):
    """(ID, data) of PLANT_STATUS or CTRL_STATUS -> its CycleCounter or CycleEcho."""
    signals = {codec.spec("PLANT_STATUS").frame_id: "CycleCounter", codec.spec("CTRL_STATUS").frame_id: "CycleEcho"}

    def counter(can_id: int, data: bytes) -> int:
        return int(codec.db.decode_message(can_id, data, decode_choices=False)[signals[can_id]])

    return counter


def reference_samples(kind: str, run_dir: Path) -> tuple[np.ndarray, dict]:
    if kind == "cyclictest":
        text = (run_dir / "cyclictest.txt").read_text(errors="replace")
        lat = L.parse_cyclictest_verbose(text) * 1000
        extra = {"histogram_report": None}
        try:
            extra["histogram_report"] = L.cyclictest_histogram(json.loads((run_dir / "cyclictest.json").read_text()))
        except (OSError, ValueError, KeyError) as exc:
            extra["histogram_report_error"] = str(exc)
        sampler = run_dir / "stall_sampler.json"
        if sampler.exists():
            extra["machine_stalls"] = L.machine_stalls(json.loads(sampler.read_text()), STALL_SAMPLER_US)
        return lat, extra
    lat = np.asarray(json.loads((run_dir / "reference_samples.json").read_text())["lateness_ns"], dtype=np.int64)
    return lat, {"loop": "absolute 10 ms deadlines, time.sleep, SCHED_FIFO 10 + mlockall unless --no-rt, gc off"}


def analyse(spec: RunSpec, info: dict, run_dir: Path, reference_kind: str, transport: dict, flood_stats,
            bus_load_pct: float, trace: dict | None = None) -> dict:
    """One run's report: jitter, end-to-end latency, the reference, bus load and arbitration, on the timed bus
    the wire (rig.bench.wire, from the broker's trace), the checks."""
    plant = load_timing(run_dir, "plant")
    ctrl = load_timing(run_dir, "controller")
    window = (info["window"]["start_ns"], info["window"]["end_ns"])
    pj = L.plant_jitter(plant, window)
    cj = L.controller_jitter(ctrl, window)
    e2e, _ = L.end_to_end(plant, ctrl, window)
    lat, extra = reference_samples(reference_kind, run_dir)
    ref = {**L.reference_summary(lat, reference_kind), **extra, "command": info.get("reference_command"),
           "expected_samples": info.get("reference_expected_samples")}
    codec = load_codec()
    plant_ids = [s.frame_id for s in codec.sent_by("PLANT")]
    ctrl_ids = [s.frame_id for s in codec.sent_by("CONTROLLER")]
    window_s = (window[1] - window[0]) / 1e9
    frames = {"plant": pj["cycles"] * len(plant_ids), "controller": cj["rows"] * len(ctrl_ids)}
    if flood_stats is not None:
        frames["flood"] = round(flood_stats["rate_fps"] * window_s)
    bitrate = info.get("bitrate_bps") or BITRATE_BPS
    bus = L.bus_load(frames, window_s, bitrate_bps=bitrate)
    bus["frames_per_cycle"] = {"plant": len(plant_ids), "controller": len(ctrl_ids)}
    if flood_stats is not None:
        bus["flood"] = {**flood_stats, "target_pct": bus_load_pct,
                        "ids": f"0x{FLOOD_IDS[0]:03X}-0x{FLOOD_IDS[-1]:03X}"}
    arbitration = {
        "note": "response-time analysis of a real bus at the worst-case frame length"
                + ("" if trace is not None else "; " + NO_WIRE_TIME),
        "unloaded": L.can_arbitration(plant_ids + ctrl_ids, len(plant_ids), len(ctrl_ids), bitrate_bps=bitrate),
        "under_flood": L.can_arbitration(plant_ids + ctrl_ids, len(plant_ids), len(ctrl_ids), FLOOD_IDS,
                                         bitrate_bps=bitrate),
    }
    wire_report = None
    if trace is not None:
        wire_report = wire.analyse(trace, info["bitrate_bps"], plant_ids, ctrl_ids, window, _status_counter(codec))
        write_columns(wire_report["cycles"].pop("per_cycle"), run_dir / "wire_cycles.csv")
    result = {**info, "reference_kind": reference_kind, "plant": pj, "controller": cj, "end_to_end": e2e,
              "reference": ref, "ratios_lateness": L.ratios(pj["lateness_ms"], ref["lateness_ms"]),
              "transport": transport, "bus_load": bus, "arbitration": arbitration, "wire": wire_report,
              "wire_time": trace is not None, "no_wire_time_note": None if trace is not None else NO_WIRE_TIME,
              "timing_dropped_rows": {"plant": int(plant.get("dropped", 0)), "controller": int(ctrl.get("dropped", 0))}}
    allowance = 0
    if trace is not None:   # the wire is part of the loop: the contract's frames at their worst case
        allowance = round((len(plant_ids) + len(ctrl_ids)) * L.frame_bits_worst(8) * 1e9 / info["bitrate_bps"])
    result["checks"] = L.run_checks(pj, cj, e2e, ref, allowance)
    if wire_report is not None:
        result["checks"].append(wire.wire_check(wire_report))
    result["consistency"] = consistency(result)
    return result


def consistency(r: dict) -> dict:
    """The report's own invariants, each True when it holds (the test recomputes them independently)."""
    p, c, e, ref = r["plant"], r["controller"], r["end_to_end"], r["reference"]

    def ordered(s):
        return s["n"] == 0 or s["min"] <= s["p50"] <= s["p99"] <= s["p999"] <= s["max"]

    stats = [p["lateness_ms"], p["period_ms"], p["period_error_ms"], c["answer_period_ms"], c["compute_ms"],
             e["total_ms"], *e["parts_ms"].values(), ref["lateness_ms"]]
    w = r.get("wire")
    if w:
        wc = w["cycles"]
        stats += [wc["wire_ms"], wc["model_exact_ms"], wc["answer_on_wire_ms"], *wc["wait_ms"].values(),
                  w["relay_lateness_ms"], w["extra_delay"]["extra_ms"]]
    out = {
        "plant_periods_are_cycles_minus_one": p["periods"] == max(p["cycles"] - 1, 0),
        "plant_lateness_samples_are_cycles": p["lateness_ms"]["n"] == p["cycles"],
        "plant_histogram_sums_to_cycles": sum(p["lateness_histogram"]["counts"]) == p["cycles"],
        "e2e_cycles_are_plant_cycles": e["plant_cycles"] == p["cycles"],
        "e2e_statuses_sum_to_cycles": e["answered"] + e["answered_on_held"] + e["late"] + e["missing"]
        == e["plant_cycles"],
        "e2e_total_samples_are_answered": e["total_ms"]["n"] == e["answered"],
        "e2e_parts_sum_to_total_per_cycle": e["max_abs_residual_ns"] == 0,
        "controller_rows_are_reaction_plus_deadline": c["rows"] == c["reaction_cycles"] + c["deadline_cycles"],
        "reference_histogram_sums_to_samples": sum(ref["lateness_histogram"]["counts"]) == ref["samples"],
        "percentiles_ordered": all(ordered(s) for s in stats),
    }
    if w:
        per, done = r["bus_load"]["frames_per_cycle"], w["cycles"]["complete"]
        out["wire_waits_are_the_complete_cycles_frames"] = (
            w["cycles"]["wait_ms"]["plant"]["n"] == per["plant"] * done
            and w["cycles"]["wait_ms"]["controller"]["n"] == per["controller"] * done)
    rep = ref.get("histogram_report")
    if rep:
        out["cyclictest_cycles_are_samples"] = rep["cycles"] == ref["samples"]
        out["cyclictest_stalls_match_histogram"] = rep["over_stall_threshold"] == ref["stalls"]
    return out


def latency_parts(results: list[dict], out: Path) -> dict:
    """Per run label, the per-cycle parts of the end-to-end latency again, for the plots only (bench.json holds
    the statistics)."""
    parts_by_label = {}
    for r in results:
        d = out / r["label"]
        _, parts = L.end_to_end(load_timing(d, "plant"), load_timing(d, "controller"),
                                (r["window"]["start_ns"], r["window"]["end_ns"]))
        parts_by_label[r["label"]] = parts
    return parts_by_label


def report_doc(s: Settings, out: Path, reference_kind: str, results: list[dict], loadavg_start: list) -> dict:
    """bench.json: the host, the settings, the thresholds and definitions, and every run."""
    return {
        "version": 1, "view": s.view, "created": datetime.now().astimezone().isoformat(timespec="seconds"),
        "out": str(out),
        "host": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                 "kernel": platform.release(), "loadavg_start": loadavg_start, "loadavg_end": list(os.getloadavg())},
        "settings": {"duration_s": s.duration, "warmup_s": s.warmup, "interval_ms": INTERVAL_US / 1000,
                     "buses": list(s.bus), "loads": list(s.load), "bus_load_pct": s.bus_load_pct,
                     "bitrate_bps": s.bitrate,
                     "reference": reference_kind, "pings": s.pings, "strategy": s.strategy,
                     "realtime": not s.no_rt},
        "thresholds": {"mean_period_tolerance": L.MEAN_PERIOD_TOLERANCE, "std_over_period_max": L.STD_OVER_PERIOD_MAX,
                       "e2e_p99_max_ms": L.E2E_P99_MAX_NS / 1e6, "lateness_ratio_max": L.LATENESS_RATIO_MAX,
                       "lateness_floor_ms": L.LATENESS_FLOOR_NS / 1e6,
                       "degraded_cycles_max": "the reference's stall count in the same run",
                       "stall_threshold_ms": L.STALL_NS / 1e6},
        "definitions": L.__doc__,
        "wire_definitions": wire.__doc__,
        "runs": results,
    }
