"""Open-loop regression replay (``hil replay FILE --to controller``, openpilot's process replay for us).

The recorded frames are fed, in the order the bus carried them, to a fresh `ControllerNode` built with the
recorded parameter set (the ``parameters.json`` attachment, rolled back to the values of the recording's start
with the calibration log) and the recorded strategy. Each recorded calibration change is staged just before the
cycle the log says first used it, so the node commits it at that cycle's boundary, as the live controller did.
A recorded answer with no PLANT_STATUS before it was a deadline cycle of the live controller (no plant cycle in
time); the replay runs ``on_deadline`` once the frames the live controller had then are fed: by default none of
the next plant cycle's, and for a deadline that fired while a late plant cycle was arriving, as many of its
frames as the controller's ``deadline_mid_cycle`` event says. (The bus order cannot say it: on a timed bus the
answer goes out after the frame on the wire, and a loaded controller sends it milliseconds after it decided.)
Every replayed answer is compared with the recorded one signal by signal (`evaluation.replay.compare` gives the
tolerances).

On a recording of 3 s and more, with two cores, the controller's half of the node (``ControllerNode.compute``:
the calibration commits, the strategy switches and the steps, about half of the work) runs in a forked process
(`evaluation.replay.worker`), fed in batches, while this process decodes the recorded frames, encodes the
answers and compares them (``--serial`` keeps it all here). Both halves see exactly what one process would, so
the report is the same bits.

The replay is exact when the recording holds the controller's start (``hil up --record``, or ``hil record``
started before the controller); a recording that starts mid-session begins with a controller whose state was
not recorded, which the report shows as differences over the first cycles.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from controller_svc.core.controller import Controller
from controller_svc.node import PLANT_MESSAGES, ControllerNode
from controller_svc.params.store import ParameterStore
from evaluation.replay.compare import CONTROLLER_MESSAGES, Comparison, SignalDiff
from evaluation.replay.session import ReplayError, Session
from evaluation.replay.worker import ControllerForked, ControllerHere
from hil.contract import load_codec
from hil.core.codec import SignalReader
from hil.core.types import FaultFlags, Strategy


@dataclass
class ControllerReplayReport:
    file: str
    strategy: str
    answers_recorded: int
    answers_replayed: int
    deadline_cycles: int
    changes_applied: int
    overrides: dict
    signals: list[SignalDiff]
    notes: list[str]
    series: dict = field(default_factory=dict, repr=False)  # (recorded, replayed) per failed signal

    @property
    def passed(self) -> bool:
        return self.answers_recorded == self.answers_replayed and not any(s.failed for s in self.signals)

    def as_dict(self) -> dict:
        return {"file": self.file, "passed": self.passed, "strategy": self.strategy,
                "answers_recorded": self.answers_recorded, "answers_replayed": self.answers_replayed,
                "deadline_cycles": self.deadline_cycles, "changes_applied": self.changes_applied,
                "overrides": self.overrides, "notes": self.notes, "signals": [s.as_dict() for s in self.signals]}


class _Answer(NamedTuple):
    index: int        # stream position of its first frame
    ts: int           # bus time of its first frame
    echo: int | None  # CTRL_STATUS.CycleEcho (None if the burst has no readable status)
    timed_out: bool   # INPUT_TIMEOUT set
    strategy: Strategy | None


_STRATEGY_OF = Strategy._value2member_map_
_TIMEOUT_BIT = int(FaultFlags.INPUT_TIMEOUT)


def _read_status(ctrl_status: SignalReader, data: bytes) -> tuple[int, bool, Strategy] | None:
    """A recorded CTRL_STATUS as the scan reads it: (echo, INPUT_TIMEOUT set, strategy), None if unreadable."""
    try:
        d = ctrl_status(data)
        strategy = _STRATEGY_OF.get(int(d["Strategy"]))
        if strategy is None:
            return None
        return int(d["CycleEcho"]), bool(int(d["FaultFlags"]) & _TIMEOUT_BIT), strategy
    except (KeyError, ValueError):
        return None


def _scan_answers(frames, codec) -> tuple[list[_Answer], list[tuple[int, int]]]:
    """The recorded controller answers and the plant cycles ((stream position, counter) of each PLANT_STATUS)."""
    status_id, answer_ids = codec.spec("PLANT_STATUS").frame_id, {codec.spec(n).frame_id for n in CONTROLLER_MESSAGES}
    last_id = codec.spec("CTRL_STATUS").frame_id
    plant_status = SignalReader(codec, "PLANT_STATUS", ("CycleCounter",))
    ctrl_status = SignalReader(codec, "CTRL_STATUS", ("CycleEcho", "FaultFlags", "Strategy"))
    answers: list[_Answer] = []
    statuses: list[tuple[int, int]] = []
    first: tuple[int, int] | None = None
    for k, (ts, fid, data) in enumerate(frames):
        if fid == status_id:
            try:
                counter = int(plant_status(data)["CycleCounter"])
            except (KeyError, ValueError):  # (a with-statement costs more than the scan's other work here)
                continue
            statuses.append((k, counter))
        elif fid in answer_ids:
            if first is None:
                first = (k, ts)
            if fid == last_id:
                status = _read_status(ctrl_status, data)
                answers.append(_Answer(first[0], first[1], *status) if status is not None
                               else _Answer(first[0], first[1], None, False, None))
                first = None
    return answers, statuses


def first_strategy(frames, codec) -> str:
    """``_strategy_of(_scan_answers(frames, codec)[0])``, reading up to the first CTRL_STATUS only."""
    last_id = codec.spec("CTRL_STATUS").frame_id
    ctrl_status = SignalReader(codec, "CTRL_STATUS", ("CycleEcho", "FaultFlags", "Strategy"))
    for _, fid, data in frames:
        if fid == last_id:
            status = _read_status(ctrl_status, data)
            return status[2].name.lower() if status is not None else "proposed"
    return "proposed"


def _strategy_of(answers: list[_Answer]) -> str:
    """The strategy of the first recorded answer ("proposed" if there is none or it is unreadable)."""
    return answers[0].strategy.name.lower() if answers and answers[0].strategy is not None else "proposed"


def _label_deadlines(answers: list[_Answer], statuses: list[tuple[int, int]]) -> list[bool]:
    """Which recorded answers were deadline cycles of the live controller.

    Every other answer answers the next plant cycle in bus order (its echo is that PLANT_STATUS's counter, and
    the status was on the bus before it); a deadline answer echoes the previous answer's cycle + 1 and is
    flagged INPUT_TIMEOUT. After a stall the two can interleave in several ways (the timer fires once or twice
    before the controller reads cycles that were already waiting), so this keeps every labelling consistent
    with the recording so far, answer by answer, preferring plant cycles, and returns one that explains all."""
    if not any(a.timed_out for a in answers):
        return [False] * len(answers)  # only an answer flagged INPUT_TIMEOUT can be a deadline cycle
    # state: (statuses consumed, echo of the last answer) -> (previous state, deadline?) for the back-trace
    frontier: dict[tuple[int, int | None], None] = {(0, None): None}
    trace: list[dict[tuple[int, int | None], tuple[tuple[int, int | None], bool]]] = []
    for a in answers:
        step: dict[tuple[int, int | None], tuple[tuple[int, int | None], bool]] = {}
        for j, last in frontier:
            if a.echo is not None and j < len(statuses) and statuses[j][1] == a.echo and statuses[j][0] < a.index:
                step.setdefault((j + 1, a.echo), ((j, last), False))
            if a.timed_out and a.echo == ((last + 1) % 65536 if last is not None else 0):
                step.setdefault((j, a.echo), ((j, last), True))
        if not step:  # nothing explains this answer (a frame the controller lost?): take it as a plant cycle
            j, last = max(frontier, key=lambda st: st[0])
            step[(min(j + 1, len(statuses)), a.echo)] = ((j, last), False)
        if len(step) > 64:
            step = dict(sorted(step.items(), key=lambda kv: -kv[0][0])[:64])
        trace.append(step)
        frontier = dict.fromkeys(step)
    labels: list[bool] = []
    state = max(frontier, key=lambda st: st[0]) if frontier else None
    for step in reversed(trace):
        prev, is_deadline = step[state]
        labels.append(is_deadline)
        state = prev
    return labels[::-1]


def _match_views(answers: list[_Answer], is_deadline: list[bool], recorded: list[tuple[int, int]]
                 ) -> dict[int, int]:
    """The recorded (cycle, frames) views on the deadline answers that echo their cycle, in order."""
    by_echo: dict[int, deque[int]] = {}
    for cycle, frames in recorded:
        by_echo.setdefault(cycle % 65536, deque()).append(frames)
    views: dict[int, int] = {}
    for i, a in enumerate(answers):
        waiting = by_echo.get(a.echo) if is_deadline[i] else None
        if waiting:
            views[i] = waiting.popleft()
    return views


PARALLEL_MIN_CYCLES = 300  # below this, starting the worker costs more than it saves
MAX_UNANSWERED_AT_END = 10  # plant cycles after the controller's last answer, sent while the stack stopped
FRAMES_PER_CYCLE = len(PLANT_MESSAGES) + len(CONTROLLER_MESSAGES)


def replay_controller(session: Session, *, file: str = "", strategy: str | None = None,
                      overrides: dict[str, float | int] | None = None, params_file: str | None = None,
                      parallel: bool | None = None) -> ControllerReplayReport:
    """``parallel``: run the controller's steps in a forked process (None: when there are two cores, fork is
    available and the recording has at least ``PARALLEL_MIN_CYCLES`` plant cycles). The report is the same
    either way."""
    codec = load_codec()
    recorded_strategy = first_strategy(session.frames, codec)
    store = _start_store(session, overrides, params_file)
    node = ControllerNode(Controller(store.snapshot(), strategy or recorded_strategy), codec, store,
                          perf_ns=lambda: 0)
    if parallel is None:
        # Forked only from a process with no other thread: a fork copies the locks other threads may hold.
        parallel = ((os.cpu_count() or 1) >= 2 and "fork" in multiprocessing.get_all_start_methods()
                    and threading.active_count() == 1
                    and len(session.frames) >= PARALLEL_MIN_CYCLES * FRAMES_PER_CYCLE)
    # The worker starts (fork) while this process scans the recorded answers.
    ctrl = ControllerForked(node, store) if parallel else ControllerHere(node, store)
    try:
        answers, statuses = _scan_answers(session.frames, codec)
        replay = _Replay(session, strategy, overrides, codec, node, ctrl, answers, statuses)
        replay.feed(session.frames)
        return replay.report(file, strategy or recorded_strategy)
    finally:
        ctrl.close()


def _start_store(session: Session, overrides: dict[str, float | int] | None, params_file: str | None
                 ) -> ParameterStore:
    """The parameters the replay starts from: the recorded start set, or ``params_file``, then ``overrides``."""
    store = ParameterStore()
    if session.initial_working is not None:
        known = {s.name for s in store.specs()}
        for name, value in session.initial_working.items():
            if name in known:
                store.stage(name, value, source="replay", op="startup")
    if params_file:
        store.load_json(params_file, discard_pending=True)  # the file replaces the recorded start set
    for name, value in (overrides or {}).items():
        store.stage(name, value, source="replay", op="startup")
    result = store.commit()
    if result.error:
        raise ReplayError(f"the parameter set is refused: {result.error}")
    return store


class _Replay:
    """One pass of the recorded frames through the node: the plant's frames in (with the deadline cycles, the
    calibration changes and the strategy switches where the recording had them), the replayed answers compared
    with the recorded ones as both sides have them."""

    def __init__(self, session: Session, strategy: str | None, overrides: dict | None, codec, node: ControllerNode,
                 ctrl: ControllerHere | ControllerForked, answers: list[_Answer], statuses: list[tuple[int, int]]):
        self.strategy, self.overrides, self.codec, self.node, self.ctrl = strategy, overrides or {}, codec, node, ctrl
        self.answers = answers
        self.notes = list(session.notes)
        self.changes = deque(session.changes)
        self.replayed: list[list[tuple[int, bytes]]] = []
        self.recorded: list[dict[int, bytes]] = []
        self.cycles = 0  # cycles run (the replayed answers, some of them still in the worker)
        self.taken = 0   # plant frames fed since the last cycle ran
        self.deadline_cycles = 0
        self.applied = 0
        self.is_deadline = _label_deadlines(answers, statuses)
        # deadline answer -> plant frames of its cycle the live controller had when it ran
        self.views = _match_views(answers, self.is_deadline, session.deadline_views)
        self.unsure: set[int] = set()  # deadline answers run without a view before plant frames of their cycle
        if session.deadline_views:
            self.notes.append(f"{len(self.views)} deadline cycle(s) ran on part of a late plant cycle: each replayed "
                              "after the frames the controller had then (its deadline_mid_cycle events)"
                              + ("" if len(self.views) == len(session.deadline_views) else
                                 f"; {len(session.deadline_views) - len(self.views)} such event(s) matched no "
                                 "recorded deadline answer"))
        self.requested = node.controller.strategy_id
        self.plant_status = SignalReader(codec, "PLANT_STATUS", ("CycleCounter",))
        self.comparison = Comparison(codec, {codec.spec(n).frame_id: n for n in CONTROLLER_MESSAGES})

    def follow_strategy(self, answer: int) -> None:
        # A switch of the live controller shows in the CTRL_STATUS of its first cycle: switch before that cycle.
        answers = self.answers
        if self.strategy is None and answer < len(answers) and answers[answer].strategy is not None \
                and answers[answer].strategy != self.requested:
            self.requested = answers[answer].strategy
            self.ctrl.request_strategy(self.requested.name.lower())

    def stage_changes_for(self, cycle: int | None) -> None:
        changes = self.changes
        while changes and cycle is not None and changes[0]["cycle"] <= cycle:
            c = changes.popleft()
            if c["parameter"] in self.overrides:
                continue  # a deliberate override wins over the recorded change
            self.ctrl.stage(c["parameter"], c["new"], c.get("op") or "set")
            self.applied += 1

    def upcoming_cycle_from_status(self, data: bytes) -> int | None:
        try:
            counter = int(self.plant_status(data)["CycleCounter"])
        except (KeyError, ValueError):
            return None
        return self.node._unwrap(counter)

    def compare_up_to(self, n: int) -> None:
        comparison, recorded, replayed = self.comparison, self.recorded, self.replayed
        for k in range(len(comparison.pairs), n):
            comparison.add(recorded[k], replayed[k])

    def run(self, request) -> None:
        self.ctrl.run(request)
        self.cycles += 1
        self.taken = 0
        answers_now = self.ctrl.ready()
        if answers_now:
            self.replayed.extend(self.node.answer_frames(*answer) for answer in answers_now)
            # Pairs are compared as both sides have them; the last replayed answer waits until the end (it may
            # be one the recording does not hold in full).
            self.compare_up_to(min(len(self.recorded), len(self.replayed) - 1))

    def due_deadlines(self, upto: int = -1) -> None:
        """Run the deadline cycles that are next, each once the live controller's view of it is fed (all those up
        to answer ``upto`` at once: the recording holds that answer's frames)."""
        answers, is_deadline, node, views = self.answers, self.is_deadline, self.node, self.views
        while self.cycles < len(answers) and is_deadline[self.cycles] and (
                self.cycles <= upto or self.taken >= views.get(self.cycles, 0)):
            if self.cycles > upto and self.cycles not in views:
                self.unsure.add(self.cycles)  # plant frames came before its answer: the controller may have had some
            self.stage_changes_for((node._cycle + 1) if node._cycle is not None else 0)
            self.follow_strategy(self.cycles)
            self.run(node.intake_deadline(answers[self.cycles].ts))
            self.deadline_cycles += 1

    def feed(self, frames: list[tuple[int, int, bytes]]) -> None:
        """The recorded frames in bus order: the plant's into the node, the controller's kept as the answers."""
        codec, node, recorded = self.codec, self.node, self.recorded
        plant_ids = {codec.spec(n).frame_id for n in PLANT_MESSAGES}
        status_id = codec.spec("PLANT_STATUS").frame_id
        ctrl_ids = {codec.spec(n).frame_id for n in CONTROLLER_MESSAGES}
        last_ctrl_id = codec.spec("CTRL_STATUS").frame_id
        deadline_at = {a.index: i for i, a in enumerate(self.answers) if self.is_deadline[i]}
        burst: dict[int, bytes] = {}
        unanswered = 0  # plant cycles run since the last recorded controller frame
        deadlines = any(self.is_deadline)  # without any, due_deadlines never has one to run
        for k, (ts, fid, data) in enumerate(frames):
            if fid in plant_ids:
                if deadlines:
                    self.due_deadlines()
                if fid == status_id:
                    self.stage_changes_for(self.upcoming_cycle_from_status(data))
                    self.follow_strategy(self.cycles)
                request = node.intake_frame(fid, data, ts)
                self.taken += 1
                if request is not None:
                    self.run(request)
                    unanswered += 1
            elif fid in ctrl_ids:
                if k in deadline_at and self.cycles <= deadline_at[k]:
                    self.due_deadlines(deadline_at[k])
                burst[fid] = data
                unanswered = 0
                if fid == last_ctrl_id:
                    recorded.append(burst)
                    burst = {}
        self.replayed.extend(node.answer_frames(*answer) for answer in self.ctrl.finish())
        self.drop_unanswered(unanswered + bool(burst), partial=bool(burst))

    def drop_unanswered(self, unanswered: int, partial: bool) -> None:
        """The replayed answers to the plant cycles at the end that the recording holds no complete answer to.

        The recording may stop in the middle of an answer; and `hil up` stops the controller and the plant at the
        same moment, so a plant behind time under load still sends the cycles in its transmit queue, which the
        recorder records and no controller answers. Up to MAX_UNANSWERED_AT_END such cycles are not compared;
        more stay a difference in the number of answers."""
        extra = len(self.replayed) - len(self.recorded)
        if not 0 < extra == unanswered <= MAX_UNANSWERED_AT_END:
            return
        del self.replayed[len(self.recorded):]
        if extra == 1 and partial:
            self.notes.append("the recording ends before the controller's last answer was complete: that cycle "
                              "is not compared")
        else:
            self.notes.append(f"the recording ends {extra} plant cycle(s) after the controller's last answer "
                              "(the controller, or the recording, stopped first): they are not compared")

    def report(self, file: str, strategy: str) -> ControllerReplayReport:
        self.compare_up_to(min(len(self.recorded), len(self.replayed)))
        signals, series = self.comparison.result()
        notes = self.notes
        if self.changes:
            notes.append(f"{len(self.changes)} recorded change(s) after the last replayed cycle were not applied")
        first = min((s.first_diff_answer for s in signals if s.failed), default=None)
        unknown = [d for d in (first, (first or 0) - 1) if d in self.unsure]
        if unknown:
            notes.append(f"the first difference is at deadline answer {unknown[0]} or just after it: if the plant was "
                         "late, that deadline may have fired during its cycle, and the recording holds no "
                         "deadline_mid_cycle event saying what the controller had of it")
        return ControllerReplayReport(
            file=file, strategy=strategy, answers_recorded=len(self.recorded),
            answers_replayed=len(self.replayed), deadline_cycles=self.deadline_cycles,
            changes_applied=self.applied, overrides=dict(self.overrides), signals=signals, notes=notes,
            series=series)


def print_controller_report(rep: ControllerReplayReport, out=None) -> None:
    w = (out or sys.stdout).write
    w(f"replay --to controller: {rep.file}\n")
    w(f"strategy {rep.strategy}; answers recorded {rep.answers_recorded}, replayed {rep.answers_replayed} "
      f"({rep.deadline_cycles} deadline cycles); calibration changes applied {rep.changes_applied}")
    w(f"; overrides {rep.overrides}\n" if rep.overrides else "\n")
    for n in rep.notes:
        w(f"note: {n}\n")
    w(f"{'signal':<26} {'tolerance':>10} {'max |diff|':>11} {'rms':>10} {'first diff (answer / cycle)':>28}\n")
    for s in rep.signals:
        first = "-" if s.first_diff_answer is None else f"{s.first_diff_answer} / {s.first_diff_cycle}"
        w(f"{s.message + '.' + s.signal:<26} {s.tolerance:>10.4g} {s.max_abs:>11.4g} {s.rms:>10.4g} {first:>28}"
          f"{'  DIFF' if s.failed else ''}\n")
    w("PASS: no difference beyond tolerance\n" if rep.passed else "FAIL: the controller's commands changed\n")


def plot_controller(rep: ControllerReplayReport, path: Path) -> None:
    import matplotlib  # why: start-up time

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # why: matplotlib only when plotting

    keys = list(rep.series)[:8]
    fig, axes = plt.subplots(len(keys), 1, figsize=(10, 2.2 * len(keys)), squeeze=False, sharex=True)
    for ax, key in zip(axes[:, 0], keys, strict=True):
        rec, new = rep.series[key]
        ax.plot(rec, label="recorded", lw=1.2)
        ax.plot(new, label="replayed", lw=1.0, ls="--")
        ax.set_ylabel(key, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("answer (controller cycle of the recording)")
    fig.suptitle(f"replay --to controller: signals that differ ({Path(rep.file).name})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
