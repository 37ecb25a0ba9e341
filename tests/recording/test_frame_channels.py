"""The recorder's per-message channels for a frame its receiver refuses: the verdict and the frame's physical
signals, inside the channel's schema (a timed bus whose transmit queue refused a catching-up plant's frames
gave counter jumps, and the record then carried the E2E counter and CRC, which its schema does not have)."""

from __future__ import annotations

import json
from pathlib import Path

from hil.contract import load_codec
from hil.recording import format as F
from hil.recording.reader import read
from hil.recording.recorder import FrameChannels
from hil.recording.writer import SessionWriter, WriterOptions
from tests.conftest import ROOT
from tests.recording.reclib import validate_all

GOLDEN = Path(ROOT) / "tests" / "data" / "golden_session.mcap"


def test_a_refused_frame_is_recorded_with_its_verdict_and_signals_within_the_schema(tmp_path):
    codec = load_codec()
    spec = codec.spec("VEH_MOTION_1")
    recorded = [m for m in read(GOLDEN, topics=[F.RAW_TOPIC, F.frame_topic(spec.name)])]
    raws = [F.decode_raw_frame(m.data) for m in recorded if m.topic == F.RAW_TOPIC]
    frames = [(r.timestamp_ns, r.data) for r in raws if r.id == spec.frame_id][:6]
    golden_docs = [json.loads(m.data) for m in recorded if m.topic == F.frame_topic(spec.name)][:6]
    kept = [0, 1, 2, 4, 5]  # the fourth never reached the bus: the fifth's alive counter jumps

    writer = SessionWriter(WriterOptions(directory=tmp_path, prefix="jump"), clock_ns=lambda: frames[0][0])
    path = writer.open()
    channels = FrameChannels(codec)
    for i in kept:
        channels.write(writer, spec.frame_id, frames[i][1], frames[i][0])
    writer.close()

    assert validate_all(path)[F.frame_topic(spec.name)] == len(kept)
    docs = [json.loads(m.data) for m in read(path, topics=[F.frame_topic(spec.name)])]
    assert [d["e2e"] for d in docs] == ["ok", "ok", "ok", "counter_jump", "ok"]
    signals = {s.name for s in spec.signals}
    for doc, i in zip(docs, kept, strict=True):
        assert set(doc) == {"timestamp_ns", "e2e", *signals}
        # the values the golden recording's receiver accepted for the same frame
        assert {k: doc[k] for k in signals} == {k: golden_docs[i][k] for k in signals}
