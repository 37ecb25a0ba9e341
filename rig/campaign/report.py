"""The campaign's report: campaign.json (every result), campaign.md (the table against the specified behaviour)
and a timeline per fault (DIR/<fault>-<mode>.png)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from hil.core.numbers import fmt
from rig.campaign.cases import DETECT_WITHIN, RECOVER_WITHIN, SAFE_WITHIN
from rig.campaign.judge import Result


def write_report(results: list[Result], out: Path, extras: dict) -> None:
    """campaign.json, campaign.md (the table) and a timeline PNG per bus, process and service fault."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {"spec": {"detect_within_cycles": DETECT_WITHIN, "safe_within_cycles": SAFE_WITHIN,
                    "recover_within_cycles": RECOVER_WITHIN},
           "results": [{**asdict(r), "verdict": r.verdict} for r in results]}
    (out / "campaign.json").write_text(json.dumps(doc, indent=1))
    lines = ["# Fault campaign", "",
             f"Specified: detection within {DETECT_WITHIN} cycles, safe state within {SAFE_WITHIN} (when the fault "
             f"lasts 3 cycles or more), recovery within {RECOVER_WITHIN} after it clears, nothing lost outside the "
             "fault window, the other services keep running, the recording stays valid, no traceback. Cycles are "
             "10 ms plant cycles; detection and safe state count the onset cycle as 1, recovery counts the cycles "
             "after the fault cleared.", "",
             "| fault | mode | what | window | detect | safe | recover | lost outside | recording | verdict |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        if r.kind == "file":
            lines.append(f"| {r.name} | {r.mode} | {r.what} | – | exit {r.exit_code} | – | – | – | – | "
                         f"{r.verdict} |")
            continue
        window = "–" if r.onset is None else f"{r.onset}–{r.clear}"
        rec = "valid" if r.recording_valid else "INVALID"
        lines.append(f"| {r.name} | {r.mode} | {r.what} | {window} | {fmt(r.detect)} | "
                     f"{fmt(r.safe) if r.sustained else 'n/a'} | {fmt(r.recover)} | {fmt(r.lost_outside)} | "
                     f"{rec} | {r.verdict} |")
    failed = [r for r in results if r.verdict != "met"]
    lines += ["", f"{len(results) - len(failed)} of {len(results)} met."]
    if failed:
        lines += ["", "## Not met", ""]
        lines += [f"- **{r.name}** ({r.mode}): {'; '.join(r.failures) or r.error}" for r in failed]
    wires = [r for r in results if r.kind == "wire" and r.bus]
    if wires:
        lines += ["", "## On the wire (timed local bus, 500 kbit/s)", ""]
        lines += [f"- **{r.name}**: {wire_facts(r.bus)}" for r in wires]
    files = [r for r in results if r.kind == "file"]
    if files:
        lines += ["", "## Start-up messages", ""]
        lines += [f"- {r.name}: exit {r.exit_code}: `{r.message}`" for r in files]
    (out / "campaign.md").write_text("\n".join(lines) + "\n")
    for r in results:
        if r.kind != "file" and (r.name, r.mode) in extras:
            timeline_png(r, extras[(r.name, r.mode)], out / f"{r.name}-{r.mode}.png")


def wire_facts(bus: dict) -> str:
    """One line of what the bus model counted in a wire fault's run (rig.campaign.wire's Result.bus)."""
    parts = [f"fault {fmt(bus.get('fault_ms'), 1)} ms", f"error frames {fmt(bus.get('error_frames'))}"]
    for node in ("plant", "controller"):
        n = bus.get(f"{node}_node")
        if n:
            parts.append(f"{node} TEC max {fmt(n['tec_max'])}, REC max {fmt(n['rec_max'])} "
                         f"({', '.join(n['states'])}; bus-off {n['bus_offs']}x)")
    if bus.get("frames_measured"):
        parts.append(f"{bus['frames_measured']} contract frames: worst wait {bus['worst_wait_ns'] / 1000:.0f} us, "
                     f"worst behind the babbler {bus['worst_block_ns'] / 1000:.0f} us (bound "
                     f"{bus['max_block_ns'] / 1000:.0f} us)")
    return "; ".join(parts)


def timeline_png(r: Result, extra: dict, path: Path) -> None:
    """Both services' modes per cycle, the flagged cycles and the fault's window."""
    import matplotlib  # why: start-up time (matplotlib only when plotting)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # why: as above

    tl = extra["main"]
    fig, axes = plt.subplots(2, 1, figsize=(9, 4.2), sharex=True)
    for ax, table, label, names in ((axes[0], tl.ctrl, "controller", ("INIT", "NORMAL", "DEGRADED", "FAULT")),
                                    (axes[1], tl.plant, "plant", ("IDLE", "RUNNING", "SAFE", "FINISHED", "FAULT"))):
        cs = sorted(table)
        if cs:
            ax.step(cs, [table[c][0] for c in cs], where="post", lw=1.2, label="mode")
            flagged = [c for c in cs if table[c][1] & (0xFF if label == "controller" else 0x83) and
                       (label == "plant" or table[c][1] & 0x83)]
            ax.plot(flagged, [table[c][0] + 0.15 for c in flagged], "|", color="tab:red", ms=6, label="flagged")
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.set_ylabel(label)
        if r.onset is not None:
            ax.axvspan(r.onset, r.clear, color="tab:orange", alpha=0.2, label="fault")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[1].set_xlabel("plant cycle (10 ms)")
    fig.suptitle(f"{r.name} ({r.mode}): detect {fmt(r.detect)}, safe {fmt(r.safe)}, recover {fmt(r.recover)} "
                 f"cycles — {r.verdict}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
