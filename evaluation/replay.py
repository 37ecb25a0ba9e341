"""Regression replay of a recorded session: open loop through today's controller, or closed loop again.

**Open loop (`hil replay FILE --to controller`, openpilot's process replay for us).** The recorded frames
are fed, in the order the bus carried them, to a fresh `ControllerNode` built with the recorded parameter
set (the `parameters.json` attachment, rolled back to the values of the recording's start with the
calibration log) and the recorded strategy. Each recorded calibration change is staged just before the cycle
the log says first used it, so the node commits it at that cycle's boundary, as the live controller did.
A recorded answer with no PLANT_STATUS before it was a deadline cycle of the live controller (no plant cycle
in time); the replay runs `on_deadline` at the same point of the stream. Every replayed answer is compared with
the recorded one signal by signal (physical values of STEER_CMD, TORQUE_CMD, CTRL_COORD and CTRL_STATUS),
with these tolerances:

* one quantisation step of the signal (its DBC resolution) for the physical commands: identical inputs give
  identical frames, so anything more is a change of behaviour;
* exact for the enumerations and flags (Strategy, CtrlMode, FaultFlags, CycleEcho);
* ParamVersion is compared as the change since the first answer (the replay's store counts its own versions);
* ComputeTime, the DEADLINE_OVERRUN fault bit (a step over its wall-clock budget) and the E2E counter and CRC
  are not compared (timing, and the transmitter's own state).

On a recording of 3 s and more, with two cores, the controller's half of the node (`ControllerNode.compute`:
the calibration commits, the strategy switches and the steps, about half of the work) runs in a forked
process, fed in batches, while this process decodes the recorded frames, encodes the answers and compares them
(`--serial` keeps it all here). Both halves see exactly what one process would, so the report is the same bits.

The replay is exact when the recording holds the controller's start (`hil up --record`, or `hil record`
started before the controller); a recording that starts mid-session begins with a controller whose state
was not recorded, which the report shows as differences over the first cycles.

**Closed loop (`hil replay FILE --resimulate`).** The recorded run's manoeuvre, speed, μ, seed and noise
(its RunInfo) are run again in process (bit for bit the lockstep trajectory of the service pair) with the
recorded parameters, or with `--param` / `--params-file` / `--strategy`. Table 5 metrics of both runs, computed
the same way from the recorded plant and controller states and from the new run's logs over the same cycles,
are compared side by side, with the time series in a PNG. A lockstep recording resimulated with nothing
changed reproduces its metrics exactly.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import traceback
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import msgspec
import numpy as np

from controller_svc.core.controller import Controller
from controller_svc.core.types import FaultFlags
from controller_svc.node import PLANT_MESSAGES, ControllerNode, CycleRequest, answer_of
from controller_svc.params.store import ParameterError, ParameterStore
from hil.contract import load_codec
from hil.core.types import PlantFlags, PlantMode, Strategy
from hil.recording import format as F
from hil.recording.reader import ReadResult, RecordingReadError, read

CONTROLLER_MESSAGES = ("STEER_CMD", "TORQUE_CMD", "CTRL_COORD", "CTRL_STATUS")
NOT_COMPARED = {"ComputeTime"}
EXACT = {"Strategy", "CtrlMode", "FaultFlags", "CycleEcho", "ParamVersion"}


_json = msgspec.json.decode


class _RawFrame(msgspec.Struct):
    """The fields of a /can/raw message that the replay reads (msgspec turns the base64 data into bytes)."""

    timestamp_ns: int
    id: int
    is_extended: bool
    is_error: bool
    is_rtr: bool
    data: bytes


_raw_frame = msgspec.json.Decoder(_RawFrame).decode


class _IntSignals:
    """Some signals of one message read with the codec's bit layout (``Codec.layouts``), as
    ``decode_message(..., decode_choices=False)`` gives them, at a fraction of its cost (the replay reads
    PLANT_STATUS and CTRL_STATUS several times a cycle). Only for signals of scale 1 and offset 0, whose
    decoded values are the raw integers; a frame of another length, or a message without a layout, goes to
    cantools, which decides what it is (so errors stay cantools' errors)."""

    def __init__(self, codec, name: str, signals: tuple[str, ...] | None = None) -> None:
        spec = codec.spec(name)
        self.frame_id, self._length, self._decode = spec.frame_id, spec.length, codec.db.decode_message
        wanted = {sig.name for sig in spec.signals} if signals is None else set(signals)
        layout = codec.layouts.get(name)
        integer = all(sig.scale == 1 and sig.offset == 0 for sig in spec.signals if sig.name in wanted)
        self._fields = None if layout is None or not integer else tuple(
            (sig_name, start, length, mask, signed)
            for sig_name, start, length, mask, signed in layout.fields if sig_name in wanted)

    def __call__(self, data: bytes) -> dict:
        fields = self._fields
        if fields is None or len(data) != self._length:
            return self._decode(self.frame_id, data, decode_choices=False)
        word = int.from_bytes(data, "little")
        out = {}
        for name, start, length, mask, signed in fields:
            raw = (word >> start) & mask
            if signed and raw >> (length - 1):
                raw -= 1 << length
            out[name] = raw
        return out


class ReplayError(ValueError):
    """The recording cannot be replayed (what is missing is said)."""


@dataclass
class Session:
    """What a replay needs from a recording."""

    frames: list[tuple[int, int, bytes]]                  # (bus time ns, id, data) in bus order
    initial_working: dict[str, float | int] | None        # parameters at the recording's start
    initial_version: int
    changes: list[dict]                                   # working-page CalibChange dicts, version order
    run_infos: list[dict]
    plant_states: list[dict]
    controller_states: list[dict]
    notes: list[str] = field(default_factory=list)


def load_session(path: str | Path, *, with_states: bool = False) -> Session:
    res = ReadResult()
    topics = [F.RAW_TOPIC, F.CALIBRATION_TOPIC, F.telemetry_topic("hil/plant/run_info")]
    if with_states:
        topics += [F.telemetry_topic("hil/plant/state"), F.telemetry_topic("hil/controller/state")]
    frames, changes, runs, plant, ctrl = [], [], [], [], []
    plant_topic, ctrl_topic = F.telemetry_topic("hil/plant/state"), F.telemetry_topic("hil/controller/state")
    raw_topic = F.RAW_TOPIC
    for m in read(path, topics=topics, result=res):
        if m.topic == raw_topic:
            try:
                fr = _raw_frame(m.data)
            except (msgspec.ValidationError, msgspec.DecodeError):
                doc = _json(m.data)  # not as the recorder writes it: read it as before, errors and all
                if not doc["is_extended"] and not doc["is_error"] and not doc["is_rtr"]:
                    frames.append((doc["timestamp_ns"], doc["id"], F.raw_frame_data(doc)))
                continue
            if not fr.is_extended and not fr.is_error and not fr.is_rtr:
                frames.append((fr.timestamp_ns, fr.id, fr.data))
        elif m.topic == F.CALIBRATION_TOPIC:
            changes.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
        elif m.topic == plant_topic:
            plant.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
        elif m.topic == ctrl_topic:
            ctrl.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
        else:
            runs.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
    if not frames:
        raise ReplayError(f"{path}: no CAN frames recorded (/can/raw is empty)")
    notes = []
    if res.truncated:
        notes.append(f"the file was not finished ({res.truncated}); replaying what it holds")
    working, version = None, 0
    att = next((a for a in res.attachments if a.name == F.PARAMS_ATTACHMENT), None)
    if att is not None:
        doc = json.loads(att.data)
        working, version = dict(doc["working"]), int(doc["param_version"])
    else:
        notes.append("no parameters.json attachment (the controller never answered the recorder): "
                     "starting from the default parameters")
    working_changes = sorted((c for c in changes if c["page"] == "working"), key=lambda c: c["version"])
    if working is not None:
        for c in reversed([c for c in working_changes if c["version"] <= version]):
            working[c["parameter"]] = c["old"]  # the attachment was taken after these: roll them back
    return Session(frames, working, version, working_changes, runs, plant, ctrl, notes)


# ----------------------------------------------------------------------------------------------- open loop


@dataclass
class SignalDiff:
    message: str
    signal: str
    tolerance: float
    compared: int = 0
    max_abs: float = 0.0
    sum_sq: float = 0.0
    first_diff_answer: int | None = None
    first_diff_cycle: int | None = None

    @property
    def rms(self) -> float:
        return math.sqrt(self.sum_sq / self.compared) if self.compared else 0.0

    @property
    def failed(self) -> bool:
        return self.first_diff_answer is not None

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("sum_sq")
        d["rms"] = self.rms
        d["failed"] = self.failed
        return d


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


def _read_status(ctrl_status: _IntSignals, data: bytes) -> tuple[int, bool, Strategy] | None:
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
    plant_status = _IntSignals(codec, "PLANT_STATUS", ("CycleCounter",))
    ctrl_status = _IntSignals(codec, "CTRL_STATUS", ("CycleEcho", "FaultFlags", "Strategy"))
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


def _first_strategy(frames, codec) -> str:
    """``_strategy_of(_scan_answers(frames, codec)[0])``, reading up to the first CTRL_STATUS only."""
    last_id = codec.spec("CTRL_STATUS").frame_id
    ctrl_status = _IntSignals(codec, "CTRL_STATUS", ("CycleEcho", "FaultFlags", "Strategy"))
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


class _ControllerHere:
    """The controller half of the replayed node in this process (``ControllerNode.compute``)."""

    def __init__(self, node: ControllerNode, store: ParameterStore) -> None:
        self.node, self.store = node, store
        self._answers: list[tuple] = []

    def stage(self, name: str, value, op: str) -> None:
        self.store.stage(name, value, source="replay", op=op)

    def request_strategy(self, name: str) -> None:
        self.node.request_strategy(name)

    def run(self, request: CycleRequest) -> None:
        self._answers.append(answer_of(self.node.compute(request)))

    def ready(self) -> list[tuple]:
        out, self._answers = self._answers, []
        return out

    def finish(self) -> list[tuple]:
        return self.ready()

    def close(self) -> None:
        pass


_STAGE, _STRATEGY, _CYCLE = 0, 1, 2


def _next_batch(conn) -> list | None:
    try:
        return conn.recv()
    except (EOFError, OSError):  # the parent is gone: nothing more will come
        return None


def _send_error(conn, exc: Exception) -> None:
    try:
        conn.send(("error", exc))
    except OSError:  # the parent is gone
        pass
    except Exception:  # an exception that does not pickle (nothing was written)
        with contextlib.suppress(OSError):
            conn.send(("error", RuntimeError(traceback.format_exc())))


def _controller_worker(conn, parent_end, node: ControllerNode, store: ParameterStore) -> None:
    """The forked process: runs the ops of each batch in order and sends back the batch's answers."""
    parent_end.close()  # the fork's copy of the parent's end: with it open, the parent's death is no EOF here
    # What the fork inherited stays out of the collector's walks: a full collection would touch (and so copy)
    # every page of the parent's heap.
    gc.freeze()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it ends this process
    try:
        while (ops := _next_batch(conn)) is not None:
            answers = []
            try:
                for op in ops:
                    if op[0] == _CYCLE:
                        answers.append(answer_of(node.compute(CycleRequest(op[1], op[2], FaultFlags(op[3]), op[4]))))
                    elif op[0] == _STAGE:
                        store.stage(op[1], op[2], source="replay", op=op[3])
                    else:
                        node.request_strategy(op[1])
            except Exception as exc:  # handed to the parent, which raises it
                _send_error(conn, exc)
                return
            try:
                conn.send(("ok", answers))
            except OSError:  # the parent is gone
                return
    finally:
        conn.close()


class _ControllerForked:
    """The controller half of the replayed node in a forked process, so that the controller's steps (about
    half of the work) run beside this process's decoding, encoding and comparing, on a second core.

    The receive side's cycle requests, the calibration changes and the strategy switches go to the worker in
    batches, in stream order; the worker answers each batch with its cycles' ``answer_of`` tuples, in order.
    The worker computes on a copy of the node made at the fork, fed exactly what ``_ControllerHere`` is fed,
    so the answers are the same bits (tests/recording/test_golden_replay.py compares the two). Changes and
    switches are checked here first (``ParameterStore.stage``, ``request_strategy``), so a bad one raises at
    the same point as in this process. At most ``WINDOW`` batches are in flight, so neither side can block
    the other on a full pipe."""

    FIRST_BATCH = 4  # cycles in the first batch: the worker starts as soon as it can
    BATCH = 32       # cycles in each later batch
    WINDOW = 8       # batches sent and not yet answered

    def __init__(self, node: ControllerNode, store: ParameterStore) -> None:
        self.node, self.store = node, store
        ctx = multiprocessing.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_controller_worker, args=(child, self._conn, node, store),
                                 name="replay-controller", daemon=True)
        self._proc.start()
        child.close()
        self._ops: list[tuple] = []
        self._cycles = 0
        self._batch = self.FIRST_BATCH
        self._in_flight = 0
        self._answers: list[tuple] = []

    def stage(self, name: str, value, op: str) -> None:
        self.store.stage(name, value, source="replay", op=op)  # validates now; this copy is never committed
        self._ops.append((_STAGE, name, value, op))

    def request_strategy(self, name: str) -> None:
        self.node.request_strategy(name)  # validates now
        self._ops.append((_STRATEGY, name))

    def run(self, request: CycleRequest) -> None:
        self._ops.append((_CYCLE, request.cycle, request.valid, int(request.flags), request.inputs))
        self._cycles += 1
        if self._cycles >= self._batch:
            self._send()
            self._batch = self.BATCH

    def _send(self) -> None:
        while self._in_flight >= self.WINDOW:
            self._receive()
        try:
            self._conn.send(self._ops)
        except OSError:
            self._stopped()
        self._in_flight += 1
        self._ops, self._cycles = [], 0

    def _stopped(self) -> None:
        """The worker is gone: what it sent last says why (the error it raised; else it died)."""
        while True:
            self._receive()  # raises the worker's error, or ReplayError at the end of its messages

    def _receive(self) -> None:
        try:
            kind, value = self._conn.recv()
        except (EOFError, OSError):
            self._proc.join(5.0)  # its exit code, once it is reaped
            raise ReplayError(f"the replay's controller process ended (exit code {self._proc.exitcode})") from None
        self._in_flight -= 1
        if kind == "error":
            raise value
        self._answers.extend(value)

    def ready(self) -> list[tuple]:
        while self._in_flight and self._conn.poll():
            self._receive()
        out, self._answers = self._answers, []
        return out

    def finish(self) -> list[tuple]:
        if self._ops:
            self._send()
        while self._in_flight:
            self._receive()
        try:
            self._conn.send(None)
        except OSError:
            self._stopped()
        self._proc.join(5.0)
        out, self._answers = self._answers, []
        return out

    def close(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
        self._conn.close()


PARALLEL_MIN_CYCLES = 300  # below this, starting the worker costs more than it saves
FRAMES_PER_CYCLE = len(PLANT_MESSAGES) + len(CONTROLLER_MESSAGES)


def replay_controller(session: Session, *, file: str = "", strategy: str | None = None,
                      overrides: dict[str, float | int] | None = None, params_file: str | None = None,
                      parallel: bool | None = None) -> ControllerReplayReport:
    """``parallel``: run the controller's steps in a forked process (None: when there are two cores, fork is
    available and the recording has at least ``PARALLEL_MIN_CYCLES`` plant cycles). The report is the same
    either way."""
    codec = load_codec()
    recorded_strategy = _first_strategy(session.frames, codec)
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
    node = ControllerNode(Controller(store.snapshot(), strategy or recorded_strategy), codec, store,
                          perf_ns=lambda: 0)
    if parallel is None:
        # Forked only from a process with no other thread: a fork copies the locks other threads may hold.
        parallel = ((os.cpu_count() or 1) >= 2 and "fork" in multiprocessing.get_all_start_methods()
                    and threading.active_count() == 1
                    and len(session.frames) >= PARALLEL_MIN_CYCLES * FRAMES_PER_CYCLE)
    # The worker starts (fork) while this process scans the recorded answers.
    ctrl = _ControllerForked(node, store) if parallel else _ControllerHere(node, store)
    try:
        answers, statuses = _scan_answers(session.frames, codec)
        return _replay_through(session, file, strategy, overrides, codec, node, ctrl, answers, statuses,
                               recorded_strategy)
    finally:
        ctrl.close()


def _replay_through(session, file, strategy, overrides, codec, node, ctrl, answers, statuses, recorded_strategy
                    ) -> ControllerReplayReport:
    plant_ids = {codec.spec(n).frame_id for n in PLANT_MESSAGES}
    status_id = codec.spec("PLANT_STATUS").frame_id
    ctrl_ids = {codec.spec(n).frame_id: n for n in CONTROLLER_MESSAGES}
    last_ctrl_id = codec.spec("CTRL_STATUS").frame_id

    changes = deque(session.changes)
    replayed: list[list[tuple[int, bytes]]] = []
    recorded: list[dict[int, bytes]] = []
    burst: dict[int, bytes] = {}
    cycles = 0  # cycles run (the replayed answers, some of them still in the worker)
    deadline_cycles = 0
    applied = 0
    is_deadline = _label_deadlines(answers, statuses)
    deadline_at = {a.index: i for i, a in enumerate(answers) if is_deadline[i]}
    requested = node.controller.strategy_id

    def follow_strategy(answer: int) -> None:
        # A switch of the live controller shows in the CTRL_STATUS of its first cycle: switch before that cycle.
        nonlocal requested
        if strategy is None and answer < len(answers) and answers[answer].strategy is not None \
                and answers[answer].strategy != requested:
            requested = answers[answer].strategy
            ctrl.request_strategy(requested.name.lower())

    def stage_changes_for(cycle: int | None) -> None:
        nonlocal applied
        while changes and cycle is not None and changes[0]["cycle"] <= cycle:
            c = changes.popleft()
            if c["parameter"] in (overrides or {}):
                continue  # a deliberate override wins over the recorded change
            ctrl.stage(c["parameter"], c["new"], c.get("op") or "set")
            applied += 1

    plant_status = _IntSignals(codec, "PLANT_STATUS", ("CycleCounter",))

    def upcoming_cycle_from_status(data: bytes) -> int | None:
        try:
            counter = int(plant_status(data)["CycleCounter"])
        except (KeyError, ValueError):
            return None
        return node._unwrap(counter)

    comparison = _Comparison(codec, ctrl_ids)

    def compare_up_to(n: int) -> None:
        for k in range(len(comparison.pairs), n):
            comparison.add(recorded[k], replayed[k])

    def run(request) -> None:
        nonlocal cycles
        ctrl.run(request)
        cycles += 1
        answers_now = ctrl.ready()
        if answers_now:
            replayed.extend(node.answer_frames(*answer) for answer in answers_now)
            # Pairs are compared as both sides have them; the last replayed answer waits until the end (it may
            # be one the recording does not hold in full).
            compare_up_to(min(len(recorded), len(replayed) - 1))

    last_trigger_after_last_answer = False

    def due_deadlines() -> None:
        # The live controller's timer fired before it read what comes next on the bus.
        nonlocal deadline_cycles
        while cycles < len(answers) and is_deadline[cycles]:
            stage_changes_for((node._cycle + 1) if node._cycle is not None else 0)
            follow_strategy(cycles)
            run(node.intake_deadline(answers[cycles].ts))
            deadline_cycles += 1

    for k, (ts, fid, data) in enumerate(session.frames):
        if fid in plant_ids:
            due_deadlines()
            if fid == status_id:
                stage_changes_for(upcoming_cycle_from_status(data))
                follow_strategy(cycles)
            request = node.intake_frame(fid, data, ts)
            if request is not None:
                run(request)
                last_trigger_after_last_answer = True
        elif fid in ctrl_ids:
            if k in deadline_at and cycles <= deadline_at[k]:
                due_deadlines()
            burst[fid] = data
            last_trigger_after_last_answer = False
            if fid == last_ctrl_id:
                recorded.append(burst)
                burst = {}
    replayed.extend(node.answer_frames(*answer) for answer in ctrl.finish())
    notes = list(session.notes)
    if len(replayed) == len(recorded) + 1 and (burst or last_trigger_after_last_answer):
        replayed.pop()  # the recording stopped before the controller's last answer was complete
        notes.append("the recording ends before the controller's last answer was complete: that cycle is not "
                     "compared")
    compare_up_to(min(len(recorded), len(replayed)))
    report = comparison.result()
    if changes:
        notes.append(f"{len(changes)} recorded change(s) after the last replayed cycle were not applied")
    return ControllerReplayReport(
        file=file, strategy=strategy or recorded_strategy, answers_recorded=len(recorded),
        answers_replayed=len(replayed), deadline_cycles=deadline_cycles, changes_applied=applied,
        overrides=dict(overrides or {}), signals=report[0], notes=notes, series=report[1])


def _compared_bits(codec, name: str) -> int:
    """Mask of a message's bits that carry compared signals (not the CRC, counter, ComputeTime, ParamVersion)."""
    mask = 0
    skip = {*NOT_COMPARED, "ParamVersion"}
    for sig_name, start, length, _, _ in codec.layouts[name].fields:
        spec = codec.spec(name)
        if sig_name in (spec.crc_signal, spec.counter_signal) or sig_name in skip:
            continue
        mask |= ((1 << length) - 1) << start
    return mask


class _Comparison:
    """Per-signal differences, answer by answer (``add``), so the comparing keeps pace with the replay. Frames
    whose compared bits are equal differ in no signal, so only the others (and CTRL_STATUS, for the echo and
    the version steps) are decoded."""

    def __init__(self, codec, ctrl_ids: dict[int, str]) -> None:
        self.codec, self.ctrl_ids = codec, ctrl_ids
        self.diffs: dict[tuple[str, str], SignalDiff] = {}
        for name in CONTROLLER_MESSAGES:
            for sig in codec.spec(name).signals:
                if sig.name in NOT_COMPARED:
                    continue
                tol = 0.0 if sig.name in EXACT else sig.resolution * (1 + 1e-9)
                self.diffs[(name, sig.name)] = SignalDiff(name, sig.name, tol)
        self.by_message = {name: [d for (m, _), d in self.diffs.items() if m == name] for name in CONTROLLER_MESSAGES}
        self.masks = {fid: _compared_bits(codec, name) for fid, name in ctrl_ids.items()}
        self.status_id = codec.spec("CTRL_STATUS").frame_id
        self.ctrl_status = _IntSignals(codec, "CTRL_STATUS")
        self.pairs: list[tuple[int, int | None, dict, dict]] = []  # (answer, echo, recorded, replayed frames)
        self.version0: dict[str, int] = {}
        self.same_frames = dict.fromkeys(CONTROLLER_MESSAGES, 0)

    def add(self, rec: dict[int, bytes], rep: list[tuple[int, bytes]]) -> None:
        i = len(self.pairs)
        status_id, version0, decode, masks = self.status_id, self.version0, self.codec.db.decode_message, self.masks
        rep_by_id = dict(rep)
        echo = None
        if status_id in rec and status_id in rep_by_id:
            st_a = self.ctrl_status(rec[status_id])
            st_b = self.ctrl_status(rep_by_id[status_id])
            echo = int(st_a["CycleEcho"])
            version0.setdefault("rec", st_a["ParamVersion"])
            version0.setdefault("rep", st_b["ParamVersion"])
            st_a["ParamVersion"] = (st_a["ParamVersion"] - version0["rec"]) % 65536
            st_b["ParamVersion"] = (st_b["ParamVersion"] - version0["rep"]) % 65536
        self.pairs.append((i, echo, rec, rep_by_id))
        for fid, name in self.ctrl_ids.items():
            if fid not in rec or fid not in rep_by_id:
                continue
            same = (int.from_bytes(rec[fid], "little") ^ int.from_bytes(rep_by_id[fid], "little")) & masks[fid] == 0
            if same and name != "CTRL_STATUS":
                self.same_frames[name] += 1  # every signal compared, none differs: counted once per frame
                continue
            if fid == status_id:
                a, b = st_a, st_b
                timing_bit = int(FaultFlags.DEADLINE_OVERRUN)
                a["FaultFlags"] = int(a["FaultFlags"]) & ~timing_bit
                b["FaultFlags"] = int(b["FaultFlags"]) & ~timing_bit
            else:
                a = decode(fid, rec[fid], decode_choices=False)
                b = decode(fid, rep_by_id[fid], decode_choices=False)
            for d in self.by_message[name]:
                delta = abs(float(b[d.signal]) - float(a[d.signal]))
                d.compared += 1
                d.max_abs = max(d.max_abs, delta)
                d.sum_sq += delta * delta
                if delta > d.tolerance and d.first_diff_answer is None:
                    d.first_diff_answer = i
                    d.first_diff_cycle = echo

    def result(self) -> tuple[list[SignalDiff], dict[str, tuple[list, list]]]:
        for name, count in self.same_frames.items():
            for d in self.by_message[name]:
                d.compared += count
        self.same_frames = dict.fromkeys(CONTROLLER_MESSAGES, 0)
        decode = self.codec.db.decode_message
        series: dict[str, tuple[list, list]] = {}
        for d in (d for d in self.diffs.values() if d.failed):  # the plots: every value of the signals that differ
            fid = self.codec.spec(d.message).frame_id
            rec_v, rep_v = [], []
            for _, _, rec, rep in self.pairs:
                if fid in rec and fid in rep:
                    rec_v.append(float(decode(fid, rec[fid], decode_choices=False)[d.signal]))
                    rep_v.append(float(decode(fid, rep[fid], decode_choices=False)[d.signal]))
            series[f"{d.message}.{d.signal}"] = (rec_v, rep_v)
        return list(self.diffs.values()), series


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


def _plot_controller(rep: ControllerReplayReport, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


# --------------------------------------------------------------------------------------------- closed loop


@dataclass
class ResimulationReport:
    file: str
    config: dict
    cycles: int
    recorded: dict
    resimulated: dict
    notes: list[str]

    @property
    def identical(self) -> bool:
        return all(_same(self.recorded[k], self.resimulated[k]) for k in self.recorded)

    def as_dict(self) -> dict:
        return {"file": self.file, "identical": self.identical, "config": self.config, "cycles": self.cycles,
                "recorded": self.recorded, "resimulated": self.resimulated, "notes": self.notes}


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    return a == b


def _run_states(session: Session, run: int | None) -> tuple[dict, list[dict], list[dict]]:
    """The RunInfo of ``run`` (default the first) and its plant and controller states, cycle 0 to the finish."""
    infos = session.run_infos
    if not infos:
        raise ReplayError("the recording has no RunInfo (hil/plant/run_info): it does not say which manoeuvre ran")
    index = 0 if run is None else next((i for i, r in enumerate(infos) if r["run_id"] == run), None)
    if index is None:
        raise ReplayError(f"no run {run} in the recording (runs: {', '.join(str(r['run_id']) for r in infos)})")
    info = infos[index]
    after = info["_log_time_ns"]
    until = infos[index + 1]["_log_time_ns"] if index + 1 < len(infos) else None
    states: list[dict] = []
    for s in session.plant_states:
        t = s["_log_time_ns"]
        if t < after or (until is not None and t >= until):
            continue
        if not states:
            if s["cycle"] == 0:
                states.append(s)
            continue
        if s["cycle"] != states[-1]["cycle"] + 1:
            break
        states.append(s)
        if s["plant_mode"] == int(PlantMode.FINISHED):
            break
    cycles = {s["cycle"] for s in states}
    ctrl: dict[int, dict] = {}
    for c in session.controller_states:
        if c["_log_time_ns"] >= after and (until is None or c["_log_time_ns"] < until) and c["cycle"] in cycles:
            ctrl[c["cycle"]] = c  # the last answer to each cycle, as the plant applied it
    return info, states, [ctrl[k] for k in sorted(cycles) if k in ctrl]


def _next_run_time(session: Session, info: dict) -> int | None:
    later = [r["_log_time_ns"] for r in session.run_infos if r["_log_time_ns"] > info["_log_time_ns"]]
    return min(later) if later else None


def _metrics_of(config, t_s, plant: dict[str, np.ndarray], yaw_ref: np.ndarray, status: dict):
    from evaluation.metrics import compute_metrics

    return compute_metrics(t_s=t_s, x_m=plant["x_m"], y_m=plant["y_m"], v_x_mps=plant["v_x_mps"],
                           beta_rad=plant["beta_rad"], a_y_mps2=plant["a_y_mps2"],
                           delta_sw_rate_radps=plant["delta_sw_rate_radps"], yaw_rate_radps=plant["yaw_rate_radps"],
                           yaw_rate_ref_radps=yaw_ref, y_ref=config.scenario.course.y_ref, **status).as_dict()


def resimulate(session: Session, *, file: str = "", run: int | None = None, strategy: str | None = None,
               overrides: dict[str, float | int] | None = None, params_file: str | None = None,
               plot: Path | None = None) -> ResimulationReport:
    from evaluation.runner import RunConfig, run_in_process

    info, states, ctrl_states = _run_states(session, run)
    if not states:
        raise ReplayError("the recording holds no plant states of that run (/hil/plant/state)")
    recorded_strategy = (Strategy(ctrl_states[0]["strategy"]).name.lower() if ctrl_states
                         else _strategy_of(_scan_answers(session.frames, load_codec())[0]))
    defaults = ParameterStore().values()
    params = {}
    if session.initial_working is not None:
        params = {k: v for k, v in session.initial_working.items() if k in defaults and defaults[k] != v}
    if params_file:
        tmp = ParameterStore()
        tmp.load_json(params_file)
        tmp.commit()
        params = {k: v for k, v in tmp.values().items() if defaults[k] != v}
    params.update(overrides or {})
    notes = list(session.notes)
    after, until = info["_log_time_ns"], _next_run_time(session, info)
    during = [c for c in session.changes if c.get("_log_time_ns", 0) >= after and
              (until is None or c.get("_log_time_ns", 0) < until)]
    before = [c for c in session.changes if c.get("_log_time_ns", 0) < after]
    for c in before:  # changes of earlier runs are the parameters this run started with
        if c["parameter"] not in (overrides or {}):
            params[c["parameter"]] = c["new"]
    calibration = tuple((c["cycle"], c["parameter"], c["new"]) for c in during
                        if c["parameter"] not in (overrides or {}) and c["page"] == "working")
    # Speeds are entered in km/h and sent in m/s: round back, so the same km/h gives the same m/s bit for bit.
    config = RunConfig(manoeuvre=info["manoeuvre"], speed_kmh=round(info["speed_mps"] * 3.6, 9), mu=info["mu"],
                       mu_est_bias=info.get("mu_est_bias", 0.0), strategy=strategy or recorded_strategy,
                       seed=info["seed"], noise=info["noise"], mass_kg=info.get("mass_kg") or None,
                       controller_params=tuple(sorted(params.items())))
    result = run_in_process(config, calibration=calibration, max_cycles=len(states))
    if calibration:
        notes.append(f"{len(calibration)} recorded calibration change(s) applied at their cycles")
    n = min(len(states), len(result.log["t_s"]))
    if len(states) < len(result.log["t_s"]):
        notes.append(f"the recording holds {len(states)} of the run's cycles; metrics cover those on both sides")
    rec_plant = {k: np.array([float(s[k]) if s[k] is not None else math.nan for s in states[:n]])
                 for k in ("x_m", "y_m", "v_x_mps", "beta_rad", "a_y_mps2", "delta_sw_rate_radps", "yaw_rate_radps")}
    rec_t = np.array([(s["t_ns"] // 1_000_000) * 0.001 for s in states[:n]])
    rec_ref = np.array([float(c["omega_r_ref_radps"]) for c in ctrl_states[:n]])
    last = states[n - 1]
    rec_status = {"cone_strikes": last["cone_strikes"], "spun": bool(last["flags"] & int(PlantFlags.SPIN)),
                  "completed": last["plant_mode"] == int(PlantMode.FINISHED) and last["progress"] >= 1.0}
    new_plant = {k: v[:n] for k, v in result.log.items()}
    new_ref = np.asarray(result.controller["omega_r_ref_radps"], dtype=float)[:n]
    new_status = {"cone_strikes": int(result.cone_strikes), "spun": bool(result.spun),
                  "completed": bool(result.completed)}
    if len(rec_ref) < n:
        raise ReplayError("the recording holds fewer controller states than plant states for that run")
    recorded = _metrics_of(config, rec_t, rec_plant, rec_ref, rec_status)
    resim = _metrics_of(config, new_plant["t_s"], new_plant, new_ref, new_status)
    config_doc = {**asdict(config), "controller_params": dict(config.controller_params)}
    report = ResimulationReport(file=file, config=config_doc, cycles=n, recorded=recorded, resimulated=resim,
                                notes=notes)
    if plot is not None:
        _plot_resim(rec_t, rec_plant, rec_ref, new_plant, new_ref, plot, file)
    return report


def _plot_resim(t, rec, rec_ref, new, new_ref, path: Path, file: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = (("y_m", "y [m]", 1.0), ("yaw_rate_radps", "yaw rate [°/s]", 180 / math.pi),
            ("beta_rad", "β [°]", 180 / math.pi), ("a_y_mps2", "a_y [m/s²]", 1.0),
            ("delta_sw_rate_radps", "δ̇_sw [°/s]", 180 / math.pi))
    fig, axes = plt.subplots(len(rows), 1, figsize=(10, 11), sharex=True)
    for ax, (key, label, k) in zip(axes, rows, strict=True):
        ax.plot(t, rec[key] * k, label="recorded", lw=1.4)
        ax.plot(t, new[key][: len(t)] * k, label="resimulated", lw=1.0, ls="--")
        if key == "yaw_rate_radps":
            ax.plot(t, rec_ref * k, label="recorded reference", lw=0.8, color="grey")
            ax.plot(t, new_ref[: len(t)] * k, label="resimulated reference", lw=0.8, ls=":", color="black")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"resimulation of {Path(file).name}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_resim_report(rep: ResimulationReport, out=None) -> None:
    w = (out or sys.stdout).write
    c = rep.config
    w(f"replay --resimulate: {rep.file}\n")
    w(f"{c['manoeuvre']} at {c['speed_kmh']:.1f} km/h, mu {c['mu']}, seed {c['seed']}, noise {c['noise']}, "
      f"{c['strategy']}; {rep.cycles} cycles; parameters {c['controller_params'] or 'defaults'}\n")
    for n in rep.notes:
        w(f"note: {n}\n")
    w(f"{'metric':<32} {'recorded':>14} {'resimulated':>14} {'difference':>12}\n")
    for k, a in rep.recorded.items():
        b = rep.resimulated[k]
        diff = (f"{b - a:+.4g}" if isinstance(a, float) and isinstance(b, float) and not isinstance(a, bool)
                else ("" if a == b else "changed"))
        w(f"{k:<32} {_fmt(a):>14} {_fmt(b):>14} {diff:>12}\n")
    w("IDENTICAL: the run reproduces the recorded metrics exactly\n" if rep.identical
      else "DIFFERENT: the metrics changed (see the table)\n")


def _fmt(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


# ------------------------------------------------------------------------------------------------------ CLI


def _overrides(items: list[str]) -> dict[str, float | int]:
    store = ParameterStore()
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise ReplayError(f"--param wants NAME=VALUE, got {item!r}")
        spec = store.spec(name.strip())
        try:
            out[spec.name] = int(value) if spec.type == "int" else float(value)
        except ValueError:
            raise ReplayError(f"--param {item!r}: {value!r} is not a number") from None
        store.stage(spec.name, out[spec.name])
    return out


def run(args) -> int:
    report_dir = Path(args.report) if args.report else None
    try:
        overrides = _overrides(args.param)
        if report_dir is not None:
            report_dir.mkdir(parents=True, exist_ok=True)
        session = load_session(args.file, with_states=args.resimulate)
        if args.resimulate:
            rep = resimulate(session, file=args.file, run=args.run, strategy=args.strategy, overrides=overrides,
                             params_file=args.params_file,
                             plot=report_dir / "resimulation.png" if report_dir else None)
            print_resim_report(rep)
            if report_dir is not None:
                (report_dir / "resimulation.json").write_text(json.dumps(rep.as_dict(), indent=1) + "\n")
            return 0 if rep.identical else 1
        rep = replay_controller(session, file=args.file, strategy=args.strategy, overrides=overrides,
                                params_file=args.params_file, parallel=False if args.serial else None)
        print_controller_report(rep)
        if report_dir is not None:
            (report_dir / "replay_controller.json").write_text(json.dumps(rep.as_dict(), indent=1) + "\n")
            if rep.series:
                _plot_controller(rep, report_dir / "replay_controller.png")
        return 0 if rep.passed else 1
    except (ReplayError, RecordingReadError, ParameterError) as exc:
        print(f"hil replay: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"hil replay: {exc.strerror or exc}: {exc.filename or ''}", file=sys.stderr)
        return 2
