"""The bench's report: the summary table printed and written to summary.txt (one column per run, the rows of
the view), and the plots (wake-up lateness histograms, the end-to-end latency's composition)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil import latency as L
from hil.core.numbers import fmt


def _f(v, nd: int = 3) -> str:
    """The summary's number style: `nd` decimals, "-" for a missing value."""
    return fmt(v, nd, missing="-")


def _pp(s: dict, a: str = "p50", b: str = "p99") -> str:
    return f"{_f(s[a])}/{_f(s[b])}"


_BROWSER_ROW = ("Browser on the dashboard, rendered frames/s", lambda r: _f((r.get("browser") or {}).get("fps"), 1))


def _w(r: dict) -> dict:
    return r["wire"]


def _us(v) -> str:
    return _f(None if v is None else v * 1000, 1)


def _rows_wire() -> list:
    """The timed bus, from the broker's trace (rig.bench.wire); '-' on a bus without wire time."""
    R = [("Timed bus, the broker's trace (ms unless said)", None)]
    R.append(("  bit rate (bit/s)", lambda r: str(r["bitrate_bps"]) if r.get("wire") else "no wire time"))
    R.append(("  cycles complete / unanswered / overlapping", lambda r: "/".join(
        str(_w(r)["cycles"][k]) for k in ("complete", "unanswered_on_wire", "answer_overlapping_next"))))
    R.append(("  wire time per cycle p50/max", lambda r: _pp(_w(r)["cycles"]["wire_ms"], "p50", "max")))
    R.append(("  model, exact stuffing, p50/max", lambda r: _pp(_w(r)["cycles"]["model_exact_ms"], "p50", "max")))
    R.append(("  model, worst case 135 bit a frame", lambda r: _f(_w(r)["cycles"]["worst_case_ms"])))
    R.append(("  measured vs model, worst cycle (%)", lambda r: _f(
        None if _w(r)["cycles"]["max_rel_deviation"] is None else 100 * _w(r)["cycles"]["max_rel_deviation"], 2)))
    R.append(("  wait for the bus, plant p50/p99", lambda r: _pp(_w(r)["cycles"]["wait_ms"]["plant"])))
    R.append(("  wait for the bus, controller p50/p99", lambda r: _pp(_w(r)["cycles"]["wait_ms"]["controller"])))
    R.append(("  answer on the wire p50/p99", lambda r: _pp(_w(r)["cycles"]["answer_on_wire_ms"])))
    R.append(("  broker relay after end of frame p50/p99", lambda r: _pp(_w(r)["relay_lateness_ms"])))
    R.append(("  extra delay by load, worst (us)", lambda r: _f(_w(r)["extra_delay"]["worst_extra_us"], 1)))
    R.append(("  its bound: (ahead + 1) x max frame (us)", lambda r: (
        f"{_f(_w(r)['extra_delay']['worst_bound_us'], 1)} ({_w(r)['extra_delay']['worst_higher_ahead']}"
        f"+{_w(r)['extra_delay']['worst_fifo_ahead']}+1)")))
    R.append(("  contract frames over their bound", lambda r: str(_w(r)["extra_delay"]["over_bound"])))
    R.append(("  lower-priority frames ahead, most (<= 1)", lambda r: str(_w(r)["extra_delay"]["most_lower_ahead"])))
    R.append(("  exact load contract/XCP/other (%)", lambda r: "/".join(
        _f(_w(r)["load_pct"][k], 1) for k in ("contract", "xcp", "other"))))
    R.append(("  DAQ signals (pyxcp, --load daq)", lambda r: _f((r.get("daq") or {}).get("signals"))))
    return R


def _rows_jitter() -> list:
    R = []
    R.append(("Plant cycle, 10 ms absolute deadlines (ms)", None))
    R.append(("  cycles in the window", lambda r: _f(r["plant"]["cycles"])))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  wake-up lateness {name}", lambda r, k=k: _f(r["plant"]["lateness_ms"][k])))
    R.append(("  period mean", lambda r: _f(r["plant"]["mean_period_ms"], 4)))
    R.append(("  period std/period", lambda r: _f(r["plant"]["std_over_period"], 4)))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max"), ("min", "min")):
        R.append((f"  period error {name}", lambda r, k=k: _f(r["plant"]["period_error_ms"][k])))
    R.append(("  overruns (period late > 1 period)", lambda r: _f(r["plant"]["overruns"])))
    R.append(("  skipped deadlines", lambda r: _f(r["plant"]["skipped_deadlines"])))
    R.append(("  stall events (> 5 ms late)", lambda r: _f(r["plant"]["stall_events"])))
    R.append(("Reference, same window (ms)", None))
    R.append(("  reference", lambda r: r["reference"]["kind"]))
    R.append(("  samples", lambda r: _f(r["reference"]["samples"])))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  wake-up lateness {name}", lambda r, k=k: _f(r["reference"]["lateness_ms"][k])))
    R.append(("  stalls (samples > 5 ms late)", lambda r: _f(r["reference"]["stalls"])))
    R.append(("  machine stalls (> 5 ms, 1 ms on every CPU)", lambda r: _f(_machine(r), 0)))
    R.append(("Ours / reference, wake-up lateness", None))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  ratio {name}", lambda r, k=k: _f(r["ratios_lateness"][k], 2)))
    R.append(("Controller (ms)", None))
    R.append(("  answer period p50/p99", lambda r: _pp(r["controller"]["answer_period_ms"])))
    R.append(("  answer period max", lambda r: _f(r["controller"]["answer_period_ms"]["max"])))
    R.append(("  compute p50/p99", lambda r: _pp(r["controller"]["compute_ms"])))
    R.append(("  compute max", lambda r: _f(r["controller"]["compute_ms"]["max"])))
    R.append(("  deadline / held / degraded cycles", lambda r: "/".join(
        str(r["controller"][k]) for k in ("deadline_cycles", "held_cycles", "degraded_cycles"))))
    R.append(("  unanswered plant cycles (late+missing)", lambda r: _f(r["end_to_end"]["unanswered"])))
    R.append(_BROWSER_ROW)
    return R + _rows_wire()


def _rows_latency() -> list:
    R = []
    R.append(("End-to-end sensor TX -> command RX at the plant (ms)", None))
    R.append(("  answered / on held / late / missing", lambda r: "/".join(
        str(r["end_to_end"][k]) for k in ("answered", "answered_on_held", "late", "missing"))))
    for k, name in (("p50", "p50"), ("p99", "p99"), ("p999", "p99.9"), ("max", "max")):
        R.append((f"  total {name}", lambda r, k=k: _f(r["end_to_end"]["total_ms"][k])))
    R.append(("  total p99 over every plant cycle", lambda r: "beyond" if r["end_to_end"]["p99_all_cycles_ms"]
              is None else _f(r["end_to_end"]["p99_all_cycles_ms"])))
    for part in L.PARTS:
        R.append((f"  {L.PART_LABELS[part]} p50/p99",
                  lambda r, part=part: _pp(r["end_to_end"]["parts_ms"][part])))
    R.append(("  mean: total = sum of the parts' means", lambda r: f"{_f(r['end_to_end']['mean_total_ms'])}="
              f"{_f(r['end_to_end']['sum_of_part_means_ms'])}"))
    R.append(("Bare transport, same run (private bus, ms)", None))
    R.append(("  1 frame each way p50/p99", lambda r: _pp(r["transport"]["rtt_1x1_ms"])))
    R.append(("  7 out + 4 back p50/p99", lambda r: _pp(r["transport"]["rtt_7x4_ms"])))
    R.append(("  stack overhead p50 (e2e-7+4-compute)", lambda r: _f(_overhead(r))))
    R.append(("Bus load, worst case (%)", None))
    R.append(("  contract frames", lambda r: _f(r["bus_load"]["load_pct"]["plant"]
                                                + r["bus_load"]["load_pct"]["controller"], 2)))
    R.append(("  flood", lambda r: _f(r["bus_load"]["load_pct"].get("flood"), 2)))
    R.append(("  total", lambda r: _f(r["bus_load"]["total_pct"], 2)))
    R.append(("A real bus would add, worst case (us)", None))
    R.append(("  wire time of 7+4 frames", lambda r: _f(r["arbitration"]["unloaded"]["wire_time_us"], 0)))
    R.append(("  blocking by other traffic (2 x B)", lambda r: _f(_arb(r)["added_by_other_traffic_us"], 0)))
    R.append(("  e2e p99 + both (ms)", lambda r: _f(None if r["end_to_end"]["total_ms"]["p99"] is None else
                                                    r["end_to_end"]["total_ms"]["p99"]
                                                    + _arb(r)["round_trip_added_us"] / 1000)))
    R.append(("Context (ms)", None))
    R.append(("  controller compute p50/p99", lambda r: _pp(r["controller"]["compute_ms"])))
    R.append(("  plant wake-up lateness p99", lambda r: _f(r["plant"]["lateness_ms"]["p99"])))
    R.append(("  reference lateness p99", lambda r: _f(r["reference"]["lateness_ms"]["p99"])))
    R.append(("  reference stalls / machine stalls / degraded cycles", lambda r: f"{r['reference']['stalls']}/"
              f"{_f(_machine(r), 0)}/{r['controller']['degraded_cycles']}"))
    R.append(_BROWSER_ROW)
    return R + _rows_wire()


def _machine(r: dict) -> int | None:
    sampled = r["reference"].get("machine_stalls")
    return sampled["stalls"] if sampled else None


def _arb(r: dict) -> dict:
    return r["arbitration"]["under_flood" if "bus" in r["load"] else "unloaded"]


def _overhead(r: dict):
    e = r["end_to_end"]["total_ms"]["p50"]
    t, c = r["transport"]["rtt_7x4_ms"]["p50"], r["controller"]["compute_ms"]["p50"]
    return None if None in (e, t, c) else round(e - t - c, 6)


def summary_text(report: dict, view: str) -> str:
    runs = report["runs"]
    rows = _rows_jitter() if view == "jitter" else _rows_latency()
    rows.append(("Checks (--check)", None))
    for k, chk in enumerate(runs[0]["checks"] if runs else []):
        rows.append((f"  {chk['name']}", lambda r, k=k: ("PASS " if r["checks"][k]["passed"] else "FAIL ")
                     + _f(r["checks"][k]["value"], 3 if isinstance(r["checks"][k]["value"], float) else 0)))
    labels = [r["label"] for r in runs]
    first = max(len(name) for name, _ in rows) + 2
    table = []
    for name, fn in rows:
        cells = None
        if fn is not None:
            cells = []
            for r in runs:
                try:
                    cells.append(fn(r))
                except (KeyError, TypeError, IndexError):
                    cells.append("-")
        table.append((name, cells))
    width = 2 + max([11, *(len(x) for x in labels), *(len(c) for _, cells in table if cells for c in cells)])
    s = report["settings"]
    lines = [f"hil bench {view}: {len(runs)} run(s) of {s['duration_s']:g} s after a {s['warmup_s']:g} s warm-up; "
             f"{report['host']['cpus']} CPUs; load average {report['host']['loadavg_start'][0]:.2f} at start, "
             f"{report['host']['loadavg_end'][0]:.2f} at end",
             f"reference: {runs[0]['reference']['command'] if runs else '-'}"]
    rt = sorted({x.split("] ", 1)[-1] for r in runs for x in r.get("stack_lines", []) if "real time" in x})
    lines += [f"services: {x}" for x in rt[:2]]
    lines.append("")
    lines.append(" " * first + "".join(x.rjust(width) for x in labels))
    for name, cells in table:
        lines.append(name if cells is None else name.ljust(first) + "".join(c.rjust(width) for c in cells))
    lines.append("")
    notes = []
    floored = [r["label"] for r in runs for chk in r["checks"] if chk["name"].startswith("wake-up") and chk["note"]]
    if floored:
        notes.append(f"Lateness check: 2x the reference's p99 is below the {L.LATENESS_FLOOR_NS / 1e6:g} ms floor in "
                     f"{', '.join(floored)}, so the floor applies (a C loop's wake-up is no fair bar for Python "
                     "services sharing 2 cores with their peer, the broker and the reference).")
    bare = [r["label"] for r in runs if not r.get("wire_time")]
    if bare:
        notes.append(f"{', '.join(bare)}: {next(r['no_wire_time_note'] for r in runs if not r.get('wire_time'))}.")
    if any(r.get("wire") for r in runs):
        notes.append("Timed bus: wire time = per burst, first start of frame to last end of frame plus its "
                     "intermission, out + back; the model counts each frame's exact bits (hil.core.canframe), the "
                     "worst case 135 bits. Extra delay = time load frames held the bus while a contract frame "
                     "waited; bound = one maximal frame per frame ahead of it, higher-priority from another node "
                     "+ ahead in its own node's FIFO (the controller's XCP DTOs share its queue), plus one "
                     "(rig.bench.wire).")
    if view == "latency":
        notes.append("The five parts sum to the total for every cycle (telescoping stamps); means add up, "
                     "percentiles do not. Latency is over the answered cycles: an answer after the plant's next "
                     "deadline counts as late, not in the percentiles; 'over every plant cycle' counts those as "
                     "beyond the deadline.")
        notes.append("Worst case on a real bus, each direction R = B + I + n*C: C = 135 bit (270 us at 500 kbit/s) "
                     "per 8-byte frame, B = C (one lower-priority frame in transmission) when other traffic is "
                     "present, I = 0 (no flood ID outranks 0x100-0x12F).")
    else:
        notes.append("Lateness = wake-up - absolute deadline; period error = period - 10 ms; stalls: wake-ups "
                     "> 5 ms late (cyclictest skips the swallowed periods, so one stall is one sample). The checks "
                     "on late cycles count the machine's stalls: cyclictest every 1 ms on every CPU, above the "
                     "services and the bus (the 10 ms reference wakes at one phase on one CPU and sleeps through "
                     "most of them).")
    lines += notes
    lines.append(f"files: {report['out']}")
    return "\n".join(lines) + "\n"


def _save(plt, fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _lateness_png(plt, r: dict, path: Path) -> str:
    """The plant's and the reference's wake-up lateness histograms, p99 dashed."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for key, name, color in (("plant", "plant wake-up (ours)", "tab:blue"),
                             ("reference", f"{r['reference']['kind']} (reference)", "tab:orange")):
        h = r[key]["lateness_histogram"]
        edges = [*h["left_edges_us"], h["left_edges_us"][-1] * 10 ** 0.25]
        edges[0] = 0.5  # [0, 1 us) drawn from 0.5 us on the log axis
        ax.stairs(np.maximum(h["counts"], 0), edges, label=name, color=color, linewidth=1.6)
        p99 = r[key]["lateness_ms"]["p99"]
        if p99:
            ax.axvline(max(p99 * 1e3, 0.5), color=color, linestyle="--", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wake-up lateness (us, log); dashed: p99")
    ax.set_ylabel("count (log)")
    ax.set_title(f"{r['label']}: wake-up lateness, {r['plant']['cycles']} plant cycles vs "
                 f"{r['reference']['samples']} reference samples")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    return _save(plt, fig, path)


def _latency_png(plt, label: str, parts: dict, path: Path) -> str:
    """The end-to-end latency's parts, cycles ranked by their total, and the composition of the mean, p50, p99
    and max cycle."""
    order = np.argsort(parts["total"], kind="stable")
    n = len(order)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [3, 2]})
    x = 100.0 * (np.arange(n) + 1) / n
    ys = [np.clip(parts[p][order], 0, None) / 1e6 for p in L.PARTS]
    a1.stackplot(x, ys, labels=[L.PART_LABELS[p] for p in L.PARTS], alpha=0.85)
    a1.set_xlabel("cycles ranked by end-to-end latency (percentile)")
    a1.set_ylabel("ms (stacked; negative stamp differences drawn as 0)")
    a1.set_title(f"{label}: end-to-end latency, {n} answered cycles")
    a1.legend(fontsize=7, loc="upper left")
    a1.grid(True, alpha=0.3)
    picks = {"p50": order[min(max(math.ceil(0.5 * n) - 1, 0), n - 1)],
             "p99": order[min(max(math.ceil(0.99 * n) - 1, 0), n - 1)], "max": order[-1]}
    names = ["mean", *picks]
    bottoms = np.zeros(len(names))
    for p in L.PARTS:
        vals = np.array([parts[p].mean(), *(parts[p][i] for i in picks.values())], dtype=float) / 1e6
        vals = np.clip(vals, 0, None)
        a2.bar(names, vals, bottom=bottoms, label=L.PART_LABELS[p])
        bottoms += vals
    a2.set_title("composition: mean and the p50 / p99 / max cycle")
    a2.set_ylabel("ms")
    a2.grid(True, axis="y", alpha=0.3)
    return _save(plt, fig, path)


def write_plots(report: dict, out: Path, parts_by_label: dict) -> list[str]:
    """lateness_<run>.png and latency_<run>.png (when the run answered any cycle); their file names."""
    import matplotlib  # why: start-up time (matplotlib only when plotting)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # why: as above

    written = []
    for r in report["runs"]:
        label = r["label"]
        written.append(_lateness_png(plt, r, out / f"lateness_{label}.png"))
        parts = parts_by_label.get(label)
        if parts is not None and len(parts["total"]) > 0:
            written.append(_latency_png(plt, label, parts, out / f"latency_{label}.png"))
    return written
