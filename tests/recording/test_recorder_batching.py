"""The recorder's hand-off from its sources to the writer: the writer takes what arrived in batches, once per
``batch_interval_s``, yet every frame keeps the time the bus gave it and arrives in bus order; what the list
cannot take is counted in ``dropped``, frame by frame, never lost silently."""

from __future__ import annotations

import threading
import uuid

import can
import pytest

from hil.recording.recorder import Recorder
from hil.recording.writer import WriterOptions
from tests.recording.reclib import raw_frames, wait_for


@pytest.fixture
def buses():
    channel = f"batch-{uuid.uuid4().hex[:8]}"
    recorder_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sender = can.Bus(interface="virtual", channel=channel)
    witness = can.Bus(interface="virtual", channel=channel)  # an independent node: the times the bus gave
    yield recorder_bus, sender, witness
    for bus in (recorder_bus, sender, witness):
        bus.shutdown()


def test_batched_frames_keep_their_bus_times_and_order(buses, tmp_path):
    recorder_bus, sender, witness = buses
    recorder = Recorder(bus=recorder_bus, session=None, options=WriterOptions(directory=tmp_path),
                        batch_interval_s=0.05)
    stop = threading.Event()
    ready = threading.Event()
    thread = threading.Thread(target=recorder.run, args=(stop,), kwargs={"on_ready": ready.set}, daemon=True)
    thread.start()
    try:
        assert ready.wait(30)
        sent = []
        for i in range(300):
            sender.send(can.Message(arbitration_id=0x700 + i % 7, data=i.to_bytes(2, "little"), is_extended_id=False))
            if i % 11 == 10:
                stop.wait(0.002)  # bursts, as a cycle's frames come
        while len(sent) < 300 and (msg := witness.recv(5.0)) is not None:
            sent.append((int(msg.timestamp * 1e9), msg.arbitration_id, bytes(msg.data)))
        wait_for(lambda: recorder.writer.messages >= 300, 30, "300 frames written")
    finally:
        stop.set()
        thread.join(10)
    assert recorder.dropped == 0
    recorded = raw_frames(recorder.writer.finished[0])
    assert [(i, d) for _, i, d in recorded] == [(i, d) for _, i, d in sent]
    # The bus's own time of each frame, to the nanosecond that float seconds hold: batching moved none.
    assert all(abs(r[0] - s[0]) < 1_000 for r, s in zip(recorded, sent, strict=True))


def test_what_the_list_cannot_take_is_counted_frame_by_frame(buses, tmp_path):
    recorder_bus, sender, _ = buses
    recorder = Recorder(bus=recorder_bus, session=None, options=WriterOptions(directory=tmp_path), queue_capacity=1)
    recorder.open_sources()  # the bus reader only: nobody writes, so the list stays full after one batch
    try:
        sender.send(can.Message(arbitration_id=0x700, data=b"\x00", is_extended_id=False))
        wait_for(lambda: len(recorder._pending) == 1, 10, "the first batch")
        for i in range(1, 50):
            sender.send(can.Message(arbitration_id=0x700, data=bytes([i]), is_extended_id=False))
        wait_for(lambda: recorder.dropped == 49, 10, "49 frames counted as dropped")
        recorder.start_recording()
    finally:
        recorder.close()  # writes what the list holds, then the footer
    assert [d for _, _, d in raw_frames(recorder.writer.finished[0])] == [b"\x00"]
    assert recorder.status().dropped == 49


def test_a_batch_interval_out_of_range_is_refused(tmp_path):
    with pytest.raises(ValueError, match="batch interval"):
        Recorder(bus=None, session=None, options=WriterOptions(directory=tmp_path), batch_interval_s=0.5)
