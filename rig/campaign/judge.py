"""The campaign's judge: what the bus says about a fault run (per-cycle service states; the fault's detection,
safe-state and recovery latencies and the frames lost outside its window) and the verdict against the specified
behaviour (rig.campaign.cases). Pure: frames and cycles in, numbers and verdicts out.

Cycle conventions (all counts in the plant's 10 ms cycles):
- the controller's CTRL_STATUS answering plant cycle c states its mode and flags *in* cycle c;
- the plant's PLANT_STATUS of cycle s is sent before cycle s's answer, so its mode and flags say what the plant did
  in the interval of cycle s - 1: the plant's state in cycle c is read from PLANT_STATUS c + 1;
- detection and safe-state latencies count the onset cycle as cycle 1 ("within 2" = in the onset cycle or the next);
- recovery counts the cycles after the fault cleared until the service is back to normal for good (0 = at once).
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field

from controller_svc.core.types import FaultFlags
from hil.core.codec import Codec
from hil.core.types import CtrlMode, PlantFlags, PlantMode
from hil.faults.core.injector import CYCLE_NS
from rig.campaign.cases import DETECT_WITHIN, RECOVER_WITHIN, SAFE_WITHIN, Case

CTRL_DETECT = FaultFlags.INPUT_E2E_INVALID | FaultFlags.INPUT_TIMEOUT | FaultFlags.INPUTS_HELD
PLANT_DETECT = PlantFlags.COMMAND_TIMEOUT | PlantFlags.COMMAND_E2E_INVALID | PlantFlags.COMMAND_HELD
STABLE_CYCLES = 20   # "back to normal for good": this many observed cycles in a row (or to the end of the run)


@dataclass
class Timeline:
    """Per plant cycle (unwrapped across plant restarts): what the bus carried."""

    plant: dict[int, tuple[int, int]] = field(default_factory=dict)   # cycle -> (PlantMode, PlantFlags) of interval
    ctrl: dict[int, tuple[int, int]] = field(default_factory=dict)    # cycle -> (CtrlMode, FaultFlags)
    status_t_ns: dict[int, int] = field(default_factory=dict)         # cycle -> receipt of its PLANT_STATUS
    plant_frames: dict[int, set[int]] = field(default_factory=dict)   # cycle -> plant IDs received for it
    ctrl_frames: dict[int, set[int]] = field(default_factory=dict)    # cycle -> controller IDs answering it
    ctrl_t_ns: dict[int, int] = field(default_factory=dict)           # cycle -> receipt of its CTRL_STATUS

    def cycle_at(self, t_ns: int) -> int | None:
        """The plant cycle running at `t_ns` (from the PLANT_STATUS receipts around it)."""
        best = None
        for c, t in self.status_t_ns.items():
            if t <= t_ns and (best is None or t > self.status_t_ns[best]):
                best = c
        if best is None:
            return min(self.status_t_ns) if self.status_t_ns else None
        return best + int((t_ns - self.status_t_ns[best]) // CYCLE_NS)


def _field(codec: Codec, message: str, signal: str) -> tuple[int, int]:
    _, start, _length, mask, _ = next(f for f in codec.layouts[message].fields if f[0] == signal)
    return start, mask


def build_timeline(frames: Iterable[tuple[int, int, bytes]], codec: Codec, *, lockstep: bool = False) -> Timeline:
    """`frames`: (receipt t_ns, CAN ID, data) in bus order. A restarted plant (its counter goes back) continues the
    count where it is in time (real time) or right after the last cycle (lockstep: virtual time stopped)."""
    tl = Timeline()
    ps_id, cs_id = codec.spec("PLANT_STATUS").frame_id, codec.spec("CTRL_STATUS").frame_id
    plant_ids = {s.frame_id for s in codec.sent_by("PLANT")}
    ctrl_ids = {s.frame_id for s in codec.sent_by("CONTROLLER")}
    f_counter, f_pmode, f_pflags = (_field(codec, "PLANT_STATUS", s) for s in ("CycleCounter", "PlantMode",
                                                                              "PlantFlags"))
    f_echo, f_cmode, f_cflags = (_field(codec, "CTRL_STATUS", s) for s in ("CycleEcho", "CtrlMode", "FaultFlags"))
    last_counter = last_global = last_t = None
    pending_plant: set[int] = set()
    pending_ctrl: set[int] = set()

    def get(word, f):
        return (word >> f[0]) & f[1]

    for t, fid, data in frames:
        if fid == ps_id and len(data) == 8:
            w = int.from_bytes(data, "little")
            counter = get(w, f_counter)
            if last_counter is None:
                g = counter
            else:
                d = (counter - last_counter) % 65536
                if 0 < d < 32768:
                    g = last_global + d
                else:   # the counter went back: a restarted plant; place it by time
                    g = last_global + (1 if lockstep else max(1, round((t - last_t) / CYCLE_NS)))
            last_counter, last_global, last_t = counter, g, t
            tl.status_t_ns[g] = t
            tl.plant[g - 1] = (get(w, f_pmode), get(w, f_pflags))   # it describes interval g - 1
            tl.plant_frames[g] = pending_plant | {fid}
            pending_plant = set()
        elif fid in plant_ids:
            pending_plant.add(fid)
        elif fid == cs_id and len(data) == 8:
            w = int.from_bytes(data, "little")
            if last_counter is None:
                continue
            d = (get(w, f_echo) - last_counter) % 65536
            g = last_global + (d if d < 32768 else d - 65536)
            tl.ctrl[g] = (get(w, f_cmode), get(w, f_cflags))
            tl.ctrl_t_ns[g] = t
            tl.ctrl_frames[g] = pending_ctrl | {fid}
            pending_ctrl = set()
        elif fid in ctrl_ids:
            pending_ctrl.add(fid)
    return tl


def ctrl_reacting(state: tuple[int, int]) -> bool:
    mode, flags = state
    return mode == CtrlMode.DEGRADED or bool(flags & CTRL_DETECT)


def ctrl_safe(state: tuple[int, int]) -> bool:
    return state[0] == CtrlMode.DEGRADED


def ctrl_normal(state: tuple[int, int]) -> bool:
    """Back in normal running: NORMAL (a held cycle within the hold is normal running's own tolerance)."""
    return state[0] == CtrlMode.NORMAL


def plant_reacting(state: tuple[int, int]) -> bool:
    mode, flags = state
    return mode == PlantMode.SAFE or bool(flags & PLANT_DETECT)


def plant_safe(state: tuple[int, int]) -> bool:
    return state[0] == PlantMode.SAFE or bool(state[1] & PlantFlags.COMMAND_TIMEOUT)


def plant_normal(state: tuple[int, int]) -> bool:
    return state[0] in (PlantMode.RUNNING, PlantMode.FINISHED) and not state[1] & PlantFlags.COMMAND_TIMEOUT


SIDES = {"controller": ("ctrl", ctrl_reacting, ctrl_safe, ctrl_normal),
         "plant": ("plant", plant_reacting, plant_safe, plant_normal)}


@dataclass
class SideResult:
    side: str
    detect: int | None = None         # cycles, the onset cycle counting as 1
    safe: int | None = None           # cycles from the start of the first sustained (>= 3 cycle) run of the fault
    recover: int | None = None        # cycles after the fault cleared until normal for good
    false_alarms: int = 0             # cycles outside the fault (and its recovery) where the side reacted


def _first(states: dict, start: int, stop: int | None, pred) -> int | None:
    for c in sorted(states):
        if c >= start and (stop is None or c < stop) and pred(states[c]):
            return c
    return None


def _recovered_at(states: dict, start: int, normal, stable: int = STABLE_CYCLES) -> int | None:
    cycles = [c for c in sorted(states) if c >= start]
    for i, c in enumerate(cycles):
        window = cycles[i:i + stable]
        if all(normal(states[k]) for k in window):
            return c
    return None


def sustained_start(affected: Iterable[int], run: int = 3) -> int | None:
    """The first cycle of the first run of `run` consecutive affected cycles (the fault outlasts the hold)."""
    cs = sorted(set(affected))
    for i in range(len(cs) - run + 1):
        if cs[i + run - 1] - cs[i] == run - 1:
            return cs[i]
    return None


def measure_side(tl: Timeline, side: str, onset: int, clear: int, affected: Iterable[int], *,
                 stable: int = STABLE_CYCLES) -> SideResult:
    """`stable`: observed cycles in a row that count as back to normal for good."""
    attr, reacting, safe, normal = SIDES[side]
    states = getattr(tl, attr)
    if tl.status_t_ns:   # after the plant's last cycle the controller's deadline timer runs on: not the run
        last = max(tl.status_t_ns) - 1
        states = {c: v for c, v in states.items() if c <= last}
    res = SideResult(side)
    det = _first(states, onset, None, reacting)
    res.detect = None if det is None else det - onset + 1
    s0 = sustained_start(affected)
    if s0 is not None:
        c = _first(states, s0, None, safe)
        res.safe = None if c is None else c - s0 + 1
    r = _recovered_at(states, clear, normal, stable)
    res.recover = None if r is None else r - clear
    end_of_reaction = clear + (res.recover if res.recover is not None else 0)
    first_seen = _first(states, -10**9, None, normal)   # the service's start-up (INIT, first answers) is no alarm
    res.false_alarms = sum(1 for c, st in states.items()
                           if (first_seen is not None and c >= first_seen) and not onset <= c <= end_of_reaction
                           and reacting(st))
    return res


def lost_frames(tl: Timeline, codec: Codec, *, exclude: tuple[int, int], plant: bool = True, ctrl: bool = True,
                first: int | None = None, last: int | None = None) -> int:
    """Contract frames missing per cycle outside `exclude` (inclusive), between the first and last cycle both
    services were seen answering."""
    plant_ids = {s.frame_id for s in codec.sent_by("PLANT")}
    ctrl_ids = {s.frame_id for s in codec.sent_by("CONTROLLER")}
    if not tl.ctrl or not tl.plant_frames:
        return 0
    lo = max(min(tl.ctrl), min(tl.plant_frames)) + 1 if first is None else first
    hi = min(max(tl.ctrl), max(tl.plant_frames)) - 1 if last is None else last
    lost = 0
    for c in range(lo, hi + 1):
        if exclude[0] <= c <= exclude[1]:
            continue
        if plant:
            lost += len(plant_ids - tl.plant_frames.get(c, set()))
        if ctrl:
            lost += len(ctrl_ids - tl.ctrl_frames.get(c, set()))
    return lost


def blocking(trace: dict, blocker: str, ids: Iterable[int], bit_ns: float, until_ns: int | None = None) -> dict:
    """From the broker's frame trace (hil.busctl.trace: columns id, node, t_queued_ns, t_start_ns, t_end_ns):
    each `ids` frame's wait for the bus (start - queued) and the part of it spent behind the frames of node
    `blocker` (their time on the wire, from SOF to the end of the intermission, 3 bits after EOF, inside
    [queued, start]); frames that start at or after `until_ns` are left out. Returns the frames looked at and the
    worst wait and blocking, in all and per ID (ns)."""
    ids = set(ids)
    rows = list(zip(trace["id"], trace["node"], trace["t_queued_ns"], trace["t_start_ns"], trace["t_end_ns"],
                    strict=True))
    busy = sorted((s, e + round(3 * bit_ns)) for _, node, _, s, e in rows if node == blocker)
    starts = [a for a, _ in busy]
    out = {"frames": 0, "worst_wait_ns": 0, "worst_block_ns": 0, "by_id": {}}
    for can_id, _, q, s, _ in rows:
        if can_id not in ids or (until_ns is not None and s >= until_ns):
            continue
        block = 0
        for a, b in busy[max(bisect.bisect_right(starts, q) - 1, 0):]:
            if a >= s:
                break
            block += max(0, min(b, s) - max(a, q))
        wait = s - q
        row = out["by_id"].setdefault(can_id, {"frames": 0, "worst_wait_ns": 0, "worst_block_ns": 0})
        for r in (out, row):
            r["frames"] += 1
            r["worst_wait_ns"] = max(r["worst_wait_ns"], wait)
            r["worst_block_ns"] = max(r["worst_block_ns"], block)
    return out


def as_dict(obj) -> dict:
    return asdict(obj)


# ---------------------------------------------------------------------------------------------------- verdict
@dataclass
class Result:
    name: str
    mode: str
    what: str
    kind: str
    onset: int | None = None
    clear: int | None = None
    sustained: bool = False
    detect: int | None = None
    safe: int | None = None
    recover: int | None = None
    lost_outside: int | None = None
    false_alarms: int = 0
    recording_valid: bool | None = None
    services_kept_running: bool | None = None
    traceback: bool = False
    exit_code: int | None = None
    message: str = ""
    sides: dict = field(default_factory=dict)
    bus: dict = field(default_factory=dict)   # wire faults: what the bus model counted (error frames, TEC, waits)
    failures: list[str] = field(default_factory=list)
    error: str = ""
    wall_s: float = 0.0

    @property
    def verdict(self) -> str:
        return "met" if not self.failures and not self.error else "NOT met"


def judge(res: Result, case: Case) -> None:
    """The verdict: every way `res` misses the specified behaviour of `case`, into `res.failures`."""
    f = res.failures
    if res.traceback:
        f.append("a traceback reached an output")
    if case.kind == "file":
        if res.exit_code != 2:
            f.append(f"exit code {res.exit_code}, not 2")
        if not res.message:
            f.append("no message on stderr")
        return
    for side in case.sides:
        s = res.sides.get(side, {})
        must_detect = res.sustained or case.kind != "process" or s.get("detect") is not None
        if must_detect and (s.get("detect") is None or s["detect"] > DETECT_WITHIN):
            f.append(f"{side}: detection {s.get('detect')} > {DETECT_WITHIN} cycles")
        if res.sustained and (s.get("safe") is None or s["safe"] > SAFE_WITHIN):
            f.append(f"{side}: safe state {s.get('safe')} > {SAFE_WITHIN} cycles")
        if s.get("recover") is None or s["recover"] > RECOVER_WITHIN:
            f.append(f"{side}: recovery {s.get('recover')} > {RECOVER_WITHIN} cycles")
    # Real time on a shared VM has reactions of its own (a stall: held cycles, a late plant): reported, not judged.
    if not case.sides and res.false_alarms and res.mode == "lockstep":
        f.append(f"{res.false_alarms} cycles reacted to a fault that needs no reaction")
    elif res.false_alarms and res.mode == "lockstep":
        f.append(f"{res.false_alarms} cycles reacted outside the fault")
    if res.lost_outside:
        f.append(f"{res.lost_outside} frames lost outside the fault window")
    if case.max_block_bits is not None:
        worst, limit = res.bus.get("worst_block_ns"), res.bus.get("max_block_ns")
        if worst is None or not res.bus.get("frames_measured"):
            f.append("no contract frame's wait for the bus was measured")
        elif worst > limit:
            f.append(f"a contract frame waited {worst / 1000:.0f} us behind the fault's frames (more than "
                     f"{case.max_block_bits} bits, {limit / 1000:.0f} us)")
    if res.recording_valid is False:
        f.append("the recording is not valid")
    if res.services_kept_running is False:
        f.append("a service stopped")


def summarise(res: Result, case: Case) -> None:
    """The run's figures from its sides': the worst side's detection, safe state and recovery."""
    sides = case.sides or ("controller", "plant")
    vals = [res.sides[s] for s in sides]

    def worst(key):
        xs = [v[key] for v in vals]
        return None if any(x is None for x in xs) else max(xs)

    res.detect = worst("detect") if case.sides else None
    res.safe = worst("safe") if res.sustained and case.sides else None
    res.recover = worst("recover")
    res.false_alarms = sum(v["false_alarms"] for v in vals) if case.sides else sum(
        1 for s in ("controller", "plant") if res.sides[s]["detect"] is not None)


def judge_own_records(res: Result, case: Case, own_tl: Timeline, onset: int, clear: int, *, stable: int = 10) -> None:
    """A row judged on the services' own per-cycle records (the bus cannot show it): the fault's cycles, each
    side's detection, safe state and recovery, and the worst of them."""
    res.onset, res.clear = onset, clear
    affected = list(range(onset, clear))
    res.sustained = sustained_start(affected) is not None
    for side in ("controller", "plant"):
        res.sides[side] = as_dict(measure_side(own_tl, side, onset, clear, affected, stable=stable))
    summarise(res, case)
