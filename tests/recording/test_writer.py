"""SessionWriter: rotation by duration and size, crash-safe flushing, options refused with a reason, a write
error that stops the file cleanly; the reader on finished and truncated files."""

from __future__ import annotations

import base64
import errno
import io
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from hil.recording import format as F
from hil.recording.reader import RecordingReadError, read, recover, scan
from hil.recording.writer import RecordingDiskError, SessionWriter, WriterOptions, _FastWriter, file_name

T0 = 1_798_761_600_000_000_000


class Clock:
    def __init__(self):
        self.now = T0

    def __call__(self):
        return self.now


def frame(i: int) -> bytes:
    return F.raw_frame_json(timestamp_ns=T0 + i, frame_id=0x100 + i % 4, data=bytes([i % 256] * 8), sender="plant")


def writer(tmp_path, clock, **kw) -> SessionWriter:
    return SessionWriter(WriterOptions(directory=tmp_path, **kw), metadata={"session": {"k": "v"}},
                         attachments=[("a.txt", "text/plain", b"hello")], clock_ns=clock)


def test_rotation_by_duration_gives_valid_files_each_with_attachments_and_metadata(tmp_path):
    clock = Clock()
    w = writer(tmp_path, clock, split_duration_s=1.0)
    w.open()
    for i in range(250):  # 2.5 s of 100 Hz
        clock.now = T0 + i * 10_000_000
        w.write(F.RAW_CHANNEL, clock.now, frame(i))
    w.close()
    assert len(w.finished) == 3
    assert w.finished[0].name == file_name("hil", T0) == "hil-20270101T000000.000Z.mcap"
    total = 0
    for path in w.finished:
        res = scan(path)
        assert res.finished and res.metadata == {"session": {"k": "v"}}
        assert [a.name for a in res.attachments] == ["a.txt"]
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
        total += summary.statistics.message_count
    assert total == 250


def test_rotation_by_size(tmp_path):
    clock = Clock()
    w = writer(tmp_path, clock, split_size_bytes=64 * 1024, compression="none")
    w.open()
    for i in range(3000):
        clock.now = T0 + i * 1_000_000
        w.write(F.RAW_CHANNEL, clock.now, frame(i))
        w.maybe_flush()
    w.close()
    assert len(w.finished) >= 3
    assert sum(scan(p).messages for p in w.finished) == 3000


def test_flush_interval_closes_chunks_so_a_torn_file_keeps_what_was_flushed(tmp_path):
    clock = Clock()
    w = writer(tmp_path, clock, flush_interval_s=0.5)
    path = w.open()
    for i in range(300):  # 3 s at 100 Hz: flushed every 0.5 s
        clock.now = T0 + i * 10_000_000
        w.write(F.RAW_CHANNEL, clock.now, frame(i))
        w.maybe_flush()
    w._file.flush()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes())  # as a SIGKILL leaves it: no footer
    w.close()
    res = scan(torn)
    assert not res.finished and 250 <= res.messages < 300  # at most the last 0.5 s missing
    result = recover(torn)
    assert result.messages == res.messages and scan(result.output).finished


@pytest.mark.parametrize("kw, needle", [
    ({"split_size_bytes": 10}, "64 KiB"), ({"split_duration_s": 0.1}, "below 1 s"),
    ({"flush_interval_s": 5.0}, "crash safety"), ({"compression": "rar"}, "compression"),
    ({"prefix": "../x"}, "prefix"),
])
def test_bad_options_are_refused_with_the_reason(tmp_path, kw, needle):
    with pytest.raises(ValueError, match=needle):
        WriterOptions(directory=tmp_path, **kw)


def test_a_write_error_fails_the_writer_once_and_leaves_a_recoverable_file(tmp_path):
    clock = Clock()
    w = writer(tmp_path, clock)
    path = w.open()
    for i in range(50):
        w.write(F.RAW_CHANNEL, T0 + i, frame(i))
    w.flush()

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    w._file.write = full
    w._file.flush = full
    with pytest.raises(RecordingDiskError, match="No space left on device"):
        for i in range(50, 100_000):
            w.write(F.RAW_CHANNEL, T0 + i, frame(i))
            w.flush()
    assert not w.is_open and "recover" in w.failed
    assert recover(path).messages == 50


def test_an_unwritable_directory_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    w = SessionWriter(WriterOptions(directory=blocker / "sub"))
    with pytest.raises(RecordingDiskError, match="cannot write a recording"):
        w.open()


def test_the_reader_refuses_what_is_not_mcap(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"PK\x03\x04 a zip")
    with pytest.raises(RecordingReadError, match="not an MCAP file"):
        list(read(bad))
    with pytest.raises(RecordingReadError, match="cannot open"):
        list(read(tmp_path / "none.mcap"))
    with pytest.raises(RecordingReadError, match="other than the source"):
        recover(bad, bad)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_the_fast_writer_writes_what_the_mcap_writer_writes(compression):
    """_FastWriter packs messages itself; the file must stay byte for byte mcap's (chunks rolled over by size and
    by flush, several channels interleaved, log times out of order, attachments and metadata between)."""
    rng = random.Random(7)
    ops = [("msg", rng.choice((1, 2, 3)), T0 + rng.randrange(-10_000, 10_000_000), rng.randbytes(rng.randrange(0, 300)),
            i) for i in range(3000)]
    ops[700:700] = [("flush",)]
    ops[1500:1500] = [("attach",), ("meta",), ("flush",), ("flush",)]
    ops[2200:2200] = [("channel",)]

    def write(cls) -> bytes:
        out = io.BytesIO()
        w = cls(out, chunk_size=16 * 1024, compression=compression)
        w.start(profile="", library="test")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        for topic in ("/a", "/b", "/c"):
            w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for op in ops:
            if op[0] == "msg":
                _, cid, t, data, seq = op
                w.add_message(channel_id=cid, log_time=t, data=data, publish_time=t + 1, sequence=seq)
            elif op[0] == "flush":
                w.flush()
            elif op[0] == "attach":
                w.add_attachment(create_time=T0, log_time=T0, name="x.json", media_type="application/json", data=b"{}")
            elif op[0] == "meta":
                w.add_metadata("run-1", {"k": "v"})
            else:
                w.register_channel(topic="/d", message_encoding="json", schema_id=sid)
        w.add_message(channel_id=4, log_time=T0, data=b"{}", publish_time=T0, sequence=0)
        w.finish()
        return out.getvalue()

    probe = _FastWriter(io.BytesIO())
    assert probe._fast, "mcap's Writer internals changed: _FastWriter fell back to the slow add_message"
    assert write(_FastWriter) == write(Writer)


@pytest.mark.parametrize(("kw", "data"), [
    ({"frame_id": 0x100, "sender": "plant", "channel": "vcan0"}, bytes(range(8))),
    ({"frame_id": 0x7FF}, b""),
    ({"frame_id": 0x1ABCDEF, "is_extended": True, "channel": 'a "quoted" 100% \\ channel'}, b"\xff" * 3),
    ({"frame_id": 0x12, "is_error": True, "is_rtr": True, "sender": "ctrl%s%d", "channel": "kanal-\u00e4"}, b"\x00"),
])
def test_the_raw_frame_template_is_raw_frame_json(kw, data):
    template = F.raw_frame_template(**kw)
    for ts, dlc in ((T0, len(data)), (0, 8), (T0 + 123_456_789, 0)):
        expected = F.raw_frame_json(timestamp_ns=ts, data=data, dlc=dlc, **kw)
        assert template % (ts, dlc, base64.b64encode(data)) == expected
