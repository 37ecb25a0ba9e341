"""A deadline cycle that fired while a late plant cycle was arriving: the live controller ran it on the part of
the cycle it had, and its answer reached the bus later (after the frame on the wire, or after the whole cycle
when the controller was slow). The replay runs that cycle where the controller did, from the controller's
``deadline_mid_cycle`` event in the recording; without the event it cannot know, and the report shows it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from controller_svc.core.controller import Controller
from controller_svc.node import (
    DEADLINE_EVENT,
    PLANT_MESSAGES,
    ControllerNode,
    deadline_event_message,
    parse_deadline_event,
)
from controller_svc.params.store import ParameterStore
from evaluation import replay as R
from hil.contract import load_codec
from hil.core.types import FaultFlags
from hil.recording.recorder import FrameChannels, TelemetryChannels
from hil.recording.writer import SessionWriter, WriterOptions
from hil.telemetry import payloads as p
from hil.telemetry.topics import EVENTS
from tests.conftest import ROOT

GOLDEN = Path(ROOT) / "tests" / "data" / "golden_session.mcap"
LATE_CYCLE = 120
START_NS = 1_798_761_600_000_000_000
CYCLE_NS = 10_000_000
FRAME_NS = 240_000  # one 8-byte frame at 500 kbit/s, about


def _plant_frames() -> list[tuple[int, int, bytes]]:
    codec = load_codec()
    ids = {codec.spec(n).frame_id for n in PLANT_MESSAGES}
    return [f for f in R.load_session(GOLDEN).frames if f[1] in ids]


def _live(plant: list[tuple[int, int, bytes]], k: int, slow: bool):
    """What a controller on the bus did with these plant frames when its deadline fired after ``k`` frames of
    LATE_CYCLE's burst: the bus as a recorder saw it (its answer after the next frame, or after the whole
    cycle if ``slow``), the index of the deadline's answer and the frames the node said it ran on."""
    codec = load_codec()
    store = ParameterStore()
    store.commit()
    node = ControllerNode(Controller(store.snapshot(), "proposed"), codec, store, perf_ns=lambda: 0)
    status_id = codec.spec("PLANT_STATUS").frame_id
    bus: list[tuple[int, int, bytes]] = []

    def put(fid: int, data: bytes) -> int:  # back to back on the bus, each cycle from its 10 ms slot on
        ts = max(bus[-1][0] + FRAME_NS if bus else 0, START_NS + cycle * CYCLE_NS)
        bus.append((ts, fid, data))
        return ts

    answers = 0
    late: list[tuple[int, bytes]] = []
    late_at = None  # plant frames of the cycle after which the late answer goes on the bus
    deadline_answer = seen = None
    cycle, in_cycle = 0, 0
    for _, fid, data in plant:
        if cycle == LATE_CYCLE and in_cycle == k and deadline_answer is None:
            late = node.on_deadline(bus[-1][0] + FRAME_NS)
            seen = node.deadline_frames
            deadline_answer, answers = answers, answers + 1
            late_at = len(PLANT_MESSAGES) if slow else k + 1
        ts = put(fid, data)
        in_cycle += 1
        out = node.on_frame(fid, data, ts)
        if late and in_cycle == late_at:
            for f, d in late:
                put(f, d)
            late = []
        if out:
            assert node.deadline_frames == 0
            for f, d in out:
                put(f, d)
            answers += 1
        if fid == status_id:
            cycle, in_cycle = cycle + 1, 0
    return bus, deadline_answer, seen


def _write(tmp_path: Path, bus, events: list[tuple[str, str]]) -> Path:
    """The recording a recorder makes of ``bus`` and of the controller's events ((code, message))."""
    writer = SessionWriter(WriterOptions(directory=tmp_path, prefix="late"), clock_ns=lambda: bus[0][0])
    path = writer.open()
    frames, telemetry = FrameChannels(load_codec()), TelemetryChannels()
    for ts, fid, data in bus:
        frames.write(writer, fid, data, ts)
    key = EVENTS.key_for("controller")
    for i, (code, message) in enumerate(events):
        ts = bus[-1][0] + i + 1
        telemetry.write(writer, EVENTS, key, p.Event(timestamp_ns=ts, service="controller", severity=p.Severity.WARNING,
                                                     code=code, message=message), ts)
    writer.close()
    return path


def _deadline(cycle: int, frames: int) -> tuple[str, str]:
    return DEADLINE_EVENT, deadline_event_message(cycle, frames)


@pytest.fixture(scope="module")
def plant():
    return _plant_frames()


def test_the_event_text_gives_back_its_cycle_and_frames():
    for cycle, n in ((0, 1), (202, 3), (70000, 6)):
        assert parse_deadline_event(deadline_event_message(cycle, n)) == (cycle, n)
    assert parse_deadline_event("strategy dyn from the next cycle") is None


@pytest.mark.parametrize("k, slow", [(1, False), (1, True), (3, True), (6, False)])
def test_a_deadline_in_a_late_cycle_replays_where_the_controller_ran_it(plant, tmp_path, k, slow):
    bus, d, seen = _live(plant, k, slow)
    assert seen == k  # the node's own count: the frames of the cycle fed before its deadline
    codec = load_codec()
    status = codec.spec("CTRL_STATUS").frame_id
    flags = [int(codec.db.decode_message(status, data)["FaultFlags"]) for _, fid, data in bus if fid == status]
    timeout = int(FaultFlags.INPUT_TIMEOUT)
    # The live controller flagged the deadline cycle and then the late cycle itself (part of it came before).
    assert flags[d] & timeout and flags[d + 1] & timeout and not flags[d - 1] & timeout

    with_event = R.load_session(_write(tmp_path, bus, [_deadline(LATE_CYCLE, k)]))
    assert with_event.deadline_views == [(LATE_CYCLE, k)]
    for parallel in (False, True):
        rep = R.replay_controller(with_event, parallel=parallel)
        assert rep.passed, [s.as_dict() for s in rep.signals if s.failed]
        assert rep.deadline_cycles == 1 and rep.answers_replayed == len(flags)
        assert any("1 deadline cycle(s) ran on part of a late plant cycle" in n for n in rep.notes)

    # Without the event the replay runs the deadline before the cycle's frames, as it must assume: the
    # difference shows at that cycle.
    without = R.replay_controller(dataclasses.replace(with_event, deadline_views=[]), parallel=False)
    assert not without.passed
    assert min(s.first_diff_answer for s in without.signals if s.failed) in (d, d + 1)
    assert any(f"the first difference is at deadline answer {d} or just after it" in n for n in without.notes)
    assert not any("the first difference" in n for n in rep.notes)


def test_an_event_for_no_recorded_deadline_is_noted_and_changes_nothing(plant, tmp_path):
    bus, _, _ = _live(plant, 0, False)  # a deadline before the late cycle's frames: no event needed
    session = R.load_session(_write(tmp_path, bus, [_deadline(LATE_CYCLE + 50, 2)]))
    rep = R.replay_controller(session, parallel=False)
    assert rep.passed and rep.deadline_cycles == 1
    assert any("1 such event(s) matched no recorded deadline answer" in n for n in rep.notes)
    assert R.replay_controller(dataclasses.replace(session, deadline_views=[]), parallel=False).passed


def test_only_the_deadline_events_are_read_as_views(tmp_path, plant):
    bus, _, _ = _live(plant[:70], 0, False)
    path = _write(tmp_path, bus, [("strategy", "strategy dyn from the next cycle"), _deadline(3, 2),
                                  (DEADLINE_EVENT, "a text of another version"), ("calib_set", "cycle 4 ran at its")])
    assert R.load_session(path).deadline_views == [(3, 2)]
