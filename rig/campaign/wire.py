"""The campaign's faults on the wire: a timed local bus at 500 kbit/s (hil.core.canbus in the broker) under bit
errors, a node driven bus-off, a stuck-dominant bus and a babbling node; in real time only (a lockstep run's bus is
instant, bit rate 0, and has no wire).

Each run: the main bus's broker at 500 kbit/s with its frame trace on, an observer, the recorder, the controller
(with its per-cycle record, `--timing-out`) and the plant (with its log, `--out`). The fault's request goes to the
broker (hil.faults.wire) at its cycle, counted from the plant's first PLANT_STATUS on the bus; a poller reads the
broker's nodes every POLL_S (state, TEC, REC). The fault lasts from its onset to the end of what it does: the
window's end, or later, the moment the last service node was seen error-active again after a bus-off.

Judged as a restarted bus is: where the wire stops the services' frames their reaction cannot be seen on it, so
detection, safe state and recovery come from the services' own per-cycle records (rig.campaign.stack.own_timeline)
and the frames lost are counted on the bus, outside the fault. Beside the verdict, in `Result.bus`: the error frames
the model counted, each service node's worst TEC and REC and the states it went through, and for a babbler every
contract frame's wait for the bus and the part of it spent behind the babbler's frames (the broker's frame trace).
"""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

from hil import busctl
from hil.faults.core import parse_fault
from hil.faults.core.spec import CYCLE_NS
from hil.faults.core.wirefaults import BitErrors, BusOff
from hil.faults.wire import WireFaultError, WireInjector
from rig.campaign import judge as fa
from rig.campaign.cases import CYCLES, Case
from rig.campaign.judge import Result, judge
from rig.campaign.stack import Stack, own_timeline, ready, recording_valid, tracebacks

BITRATE_BPS = 500_000
POLL_S = 0.005
SERVICE_NODES = ("plant", "controller")


class NodePoller:
    """The broker's nodes every POLL_S, as (t_ns, {name: row}) samples, until closed."""

    def __init__(self, channel: str):
        self.channel = channel
        self.samples: list[tuple[int, dict]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="node-poller")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                rows = busctl.nodes(self.channel)
            except busctl.BusCtlError:
                pass   # the broker is gone: the run is over
            else:
                self.samples.append((time.monotonic_ns(), {r["name"]: r for r in rows}))
            self._stop.wait(POLL_S)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def node(self, name: str) -> dict:
        """`name`'s worst TEC and REC and the states it was seen in."""
        rows = [r[name] for _, r in self.samples if name in r]
        return {"tec_max": max((r["tec"] for r in rows), default=None),
                "rec_max": max((r["rec"] for r in rows), default=None),
                "states": sorted({r["state"] for r in rows}), "bus_offs": max((r.get("bus_offs", 0) for r in rows),
                                                                              default=0)}

    def worst_gap_ms(self) -> float:
        """The longest time between two samples: a starved poller can miss a short state altogether."""
        return round(max((b[0] - a[0] for a, b in itertools.pairwise(self.samples)), default=0) / 1e6, 1)

    def back_ns(self, names, since_ns: int) -> int | None:
        """When the last of `names` that was bus-off after `since_ns` was first seen back (None: none was)."""
        off = [t for t, rows in self.samples if t >= since_ns
               and any(rows.get(n, {}).get("state") == "bus_off" for n in names)]
        if not off:
            return None
        return next((t for t, _ in self.samples if t > off[-1]), off[-1])


def _span(log: list[dict], poller: NodePoller) -> tuple[int, int]:
    """(onset, end) of the faults' effect in monotonic ns: the broker's start and end of each fault (a bus-off
    starts when asked), then the end of any bus-off it caused."""
    on = min(e["answer"].get("start_ns", e["t_ns"]) for e in log)
    off = max((e["answer"].get("until_ns") or e["t_ns"]) for e in log)
    back = poller.back_ns(SERVICE_NODES, on)
    return on, max(off, back) if back is not None else off


def _senders_hit(faults, codec) -> set[str]:
    """Whose frames the faults hit first: a bus-off its node's, bit errors their IDs' senders', the rest everyone's."""
    hit = set()
    for f in faults:
        if isinstance(f, BusOff):
            hit.add(f.node)
        elif isinstance(f, BitErrors) and f.ids is not None:
            hit |= {codec.by_id[i].sender.lower() for i in f.ids}
        else:
            hit |= set(SERVICE_NODES)
    return hit & set(SERVICE_NODES) or set(SERVICE_NODES)


def _fault_cycles(bus_tl: fa.Timeline, own_tl: fa.Timeline, on: int, off: int, hit: set[str]) -> tuple[int, int]:
    """(onset, clear) in plant cycles. Onset: the first cycle a frame of a node the fault hits had not reached the
    bus when it began (the plant's PLANT_STATUS closes its cycle, the controller's CTRL_STATUS answers it). Clear:
    the first cycle whose PLANT_STATUS is due after the fault ended, at the plant's pace of 10 ms from its last
    PLANT_STATUS before the fault (what the bus carries during and just after it may be stale)."""
    plant = [(t, c) for c, t in bus_tl.status_t_ns.items() if t <= on]
    answers = [c for c, t in bus_tl.ctrl_t_ns.items() if t <= on]
    if not plant or not answers:
        c = own_tl.cycle_at(on)
        return (c + 1, own_tl.cycle_at(off) + 1) if c is not None else (0, 0)
    t_p, g_p = max(plant)
    onset = min(g + 1 for g, side in ((g_p, "plant"), (max(answers), "controller")) if side in hit)
    return onset, max(g_p + -(-(off - t_p) // CYCLE_NS), onset)


def _blocking(channel: str, case: Case, log: list[dict], codec, on: int, off: int) -> dict:
    """A babbler's effect on the contract's frames, from the broker's frame trace over the fault."""
    babbler = next((e["answer"]["node"] for e in log if e["request"]["kind"] == "babble"), None)
    if babbler is None or case.max_block_bits is None:
        return {}
    bit_ns = 1e9 / BITRATE_BPS
    trace = busctl.trace(channel, since_ns=on, stop=True)
    contract = {s.frame_id for s in codec.specs.values() if s.protected}
    b = fa.blocking(trace, babbler, contract, bit_ns, until_ns=off)
    return {"frames_measured": b["frames"], "worst_wait_ns": b["worst_wait_ns"], "worst_block_ns": b["worst_block_ns"],
            "max_block_ns": round((case.max_block_bits or 0) * bit_ns), "log_truncated": trace["lost"] > 0,
            "by_id": {f"0x{k:03X}": v for k, v in sorted(b["by_id"].items())}}


def run_wire_case(case: Case, mode: str, workdir: Path, *, rt: bool, seed: int = 0) -> tuple[Result, dict]:
    res = Result(case.name, mode, case.what, case.kind)
    st = Stack(workdir, mode, rt=rt, bitrate_bps=BITRATE_BPS, seed=seed)
    codec = st.codec
    rec_dir, own_dir = workdir / f"{case.name}-{mode}-rec", workdir / f"{case.name}-{mode}-own"
    faults = [parse_fault(spec, codec) for spec in case.specs]
    wire = WireInjector(st.main, faults)
    stop, poller, sender, obs = threading.Event(), None, None, None
    try:
        st.broker(st.main)
        obs = st.observer(st.main)
        busctl.trace(st.main, start=True)   # every frame from here on (the babbler's blocking)
        st.start("recorder", ["hil_cli", "record", "--no-telemetry", "--out", str(rec_dir), "--flush-interval",
                              "0.2", *st.bus_args(st.main)], marker=None)
        ctrl = st.start("controller", [*st.controller_argv(st.main), "--timing-out", str(own_dir)], marker=None)
        for name in ("recorder", "controller"):
            ready(st.services[name], "READY", 60)
        plant = st.start("plant", [*st.plant_argv(st.main, CYCLES), "--out", str(own_dir)], marker=None)
        t0 = obs.first_status_ns(60)
        if t0 is None:
            raise RuntimeError("no PLANT_STATUS reached the bus")
        poller = NodePoller(st.main)
        wire.check()   # every node the fault names is on the bus by now
        sender = threading.Thread(target=wire.run, args=(t0, stop), daemon=True, name="wire-faults")
        sender.start()
        res.error = st.run_out(plant, CYCLES)
        res.services_kept_running = ctrl.alive and st.services["recorder"].alive and plant.proc.returncode == 0
        poller.close()
        if wire.log and all("answer" in e for e in wire.log):
            on, off = _span(wire.log, poller)
            res.bus = {"error_frames": busctl.stats(st.main)["error_frames"],
                       **_blocking(st.main, case, wire.log, codec, on, off)}
    except (RuntimeError, WireFaultError, busctl.BusCtlError) as exc:
        res.error = str(exc)
    finally:
        stop.set()
        if sender is not None:
            sender.join(5)
        if poller is not None:
            poller.close()
        services = st.close()
    res.traceback = tracebacks(services)
    res.recording_valid = recording_valid(rec_dir) if rec_dir.exists() else False
    refused = [e for e in wire.log if "error" in e]
    if refused or not wire.log:
        res.error = res.error or (f"the broker refused {refused[0]['fault']}: {refused[0]['error']}" if refused
                                  else "the fault was never sent")
    own_tl = own_timeline(own_dir)
    if own_tl is None or res.error:
        res.error = res.error or "the services' own records are missing"
        judge(res, case)
        return res, {"main": own_tl or fa.Timeline(), "actions": wire.log}
    if any(isinstance(f, BitErrors) for f in faults) and not res.bus.get("error_frames"):
        res.error = "the fault corrupted no frame"
    _measure(res, case, own_tl, fa.build_timeline(obs.frames, codec), codec, *_span(wire.log, poller), poller,
             _senders_hit(faults, codec))
    return res, {"main": own_tl, "actions": wire.log}


def _measure(res: Result, case: Case, own_tl: fa.Timeline, bus_tl: fa.Timeline, codec, on: int, off: int,
             poller: NodePoller, hit: set[str]) -> None:
    """Detection, safe state and recovery on the services' own records, frames lost on the bus, the bus facts."""
    onset, clear = _fault_cycles(bus_tl, own_tl, on, off, hit)
    fa.judge_own_records(res, case, own_tl, onset, clear)
    res.lost_outside = fa.lost_frames(bus_tl, codec, exclude=(onset, clear + 1))
    res.bus.update({"fault_ms": round((off - on) / 1e6, 1), "poll_gap_ms": poller.worst_gap_ms(),
                    **{f"{n}_node": poller.node(n) for n in SERVICE_NODES}})
    judge(res, case)
