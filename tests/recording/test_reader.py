"""`hil.recording.reader`: the walker against mcap's own readers (an independent implementation), message for
message, on finished files, files cut as a SIGKILL leaves them, damaged chunks and unchunked files; and
``recover`` output that mcap's indexed reader opens with matching statistics."""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from evaluation.runner import RunConfig
from evaluation.session_sim import record_in_process
from hil.recording import format as F
from hil.recording.reader import ReadResult, RecordingReadError, Walker, read, recover, scan

CYCLES = 150


# --- the reference: mcap's StreamReader ----------------------------------------------------------------------


@dataclass
class Ref:
    messages: list[tuple] = field(default_factory=list)   # (topic, schema name, log time, publish time, data)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    finished: bool = False
    error: Exception | None = None


def reference(path: Path, topics: set[str] | None = None) -> Ref:
    """What mcap's StreamReader (CRCs validated) yields before its first error."""
    ref = Ref()
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    ref.schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    ref.channels.setdefault(rec.id, rec)
                elif isinstance(rec, Message):
                    ch = ref.channels.get(rec.channel_id)
                    if ch is not None and (topics is None or ch.topic in topics):
                        ref.messages.append((ch.topic, ref.schemas[ch.schema_id].name, rec.log_time,
                                             rec.publish_time, rec.data))
                elif isinstance(rec, Attachment):
                    ref.attachments.append(rec)
                elif isinstance(rec, Metadata):
                    ref.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Footer):
                    ref.finished = True
        except Exception as exc:  # any error ends its pass, as a torn file ends ours
            ref.error = exc
    return ref


def ours(path: Path, **kw) -> tuple[list[tuple], ReadResult]:
    res = ReadResult()
    msgs = [(m.topic, m.schema_name, m.log_time_ns, m.publish_time_ns, m.data) for m in read(path, result=res, **kw)]
    assert res.messages == len(msgs)
    return msgs, res


def assert_same_as_reference(path: Path, ref: Ref | None = None) -> tuple[list[tuple], ReadResult]:
    ref = ref or reference(path)
    msgs, res = ours(path)
    assert msgs == ref.messages
    assert res.schemas == ref.schemas and res.channels == ref.channels
    assert res.attachments == ref.attachments and res.metadata == ref.metadata
    assert res.finished == ref.finished
    assert bool(res.truncated) == (ref.error is not None), (res.truncated, ref.error)
    return msgs, res


# --- the files ---------------------------------------------------------------------------------------------


@dataclass
class Source:
    """A recording's content, read with mcap's indexed reader, to write again in other shapes."""

    attachments: list[Attachment]
    metadata: dict[str, dict[str, str]]
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[tuple[int, int, int, bytes]]   # channel id, log time, publish time, data


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Source:
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), tmp_path_factory.mktemp("rec"),
                                max_cycles=CYCLES)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        msgs = [(m.channel_id, m.log_time, m.publish_time, m.data)
                for _, _, m in reader.iter_messages(log_time_order=False)]
        atts = list(reader.iter_attachments())
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert len(msgs) > 11 * CYCLES
    return Source(atts, meta, dict(summary.schemas), dict(summary.channels), msgs)


def write(source: Source, path: Path, *, chunk_size: int = 16 * 1024, compression=CompressionType.ZSTD,
          use_chunking: bool = True, data_crcs: bool = False) -> list[int]:
    """``source`` as an MCAP file; returns the file offset after each message (unchunked files only)."""
    ends = []
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=compression, use_chunking=use_chunking,
                   enable_data_crcs=data_crcs)
        w.start(profile="", library="test")
        for a in source.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for name, data in source.metadata.items():
            w.add_metadata(name, data)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in source.schemas.items()}
        channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id], c.metadata)
                       for cid, c in source.channels.items()}
        for cid, log, pub, data in source.messages:
            w.add_message(channel_ids[cid], log, data, pub)
            ends.append(fh.tell())
        w.finish()
    return ends


def chunk_spans(path: Path) -> list[tuple[int, int, int, int, int]]:
    """(start offset, end offset, messages, message start time, message end time) of every chunk, from mcap's
    own summary and chunk parser."""
    data = path.read_bytes()
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    out = []
    for ci in summary.chunk_indexes:
        body = io.BytesIO(data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length])
        chunk = Chunk.read(ReadDataStream(body))
        n = sum(isinstance(r, Message) for r in breakup_chunk(chunk, validate_crc=True))
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, n, ci.message_start_time,
                    ci.message_end_time))
    return out


@pytest.fixture(scope="module")
def chunked(source, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("files") / "chunked.mcap"
    write(source, path)
    assert len(chunk_spans(path)) >= 8
    return path


# --- finished files ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", ["zstd", "lz4", "none", "data-crc", "one-big-chunk"])
def test_a_finished_file_reads_as_mcap_reads_it(source, tmp_path, shape):
    path = tmp_path / f"{shape}.mcap"
    kw = {"zstd": {}, "lz4": {"compression": CompressionType.LZ4}, "none": {"compression": CompressionType.NONE},
          "data-crc": {"data_crcs": True}, "one-big-chunk": {"chunk_size": 1 << 20}}[shape]
    write(source, path, **kw)
    msgs, res = assert_same_as_reference(path)
    assert res.finished and res.truncated == ""
    assert len(msgs) == len(source.messages)
    assert {a.name for a in res.attachments} >= {F.DBC_ATTACHMENT}
    assert scan(path).messages == len(msgs)


def test_topics_and_attachments_filters(chunked):
    ref = reference(chunked, topics={F.RAW_TOPIC})
    msgs, res = ours(chunked, topics=[F.RAW_TOPIC], include_attachments=False)
    assert msgs == ref.messages and len(msgs) == 11 * CYCLES
    assert res.attachments == [] and res.channels == ref.channels and res.finished


def test_blocks_are_the_chunks(chunked):
    spans = chunk_spans(chunked)
    res = ReadResult()
    walker = Walker(chunked, result=res)
    blocks = []
    for block in walker.blocks():
        blocks.append((block.offset, block.end, sum(1 for _ in block), block.start_ns, block.end_ns))
        assert block.is_chunk and walker.position == block.end
    assert blocks == spans
    assert walker.first_log_ns == min(s[3] for s in spans) and res.finished
    # a chunk not iterated is skipped whole, unread
    res = ReadResult()
    skipped = list(Walker(chunked, result=res).blocks())
    assert len(skipped) == len(spans) and res.messages == 0 and res.finished


# --- killed files -----------------------------------------------------------------------------------------


def test_a_file_cut_anywhere_reads_its_complete_chunks(chunked, tmp_path):
    data = chunked.read_bytes()
    spans = chunk_spans(chunked)
    full = reference(chunked).messages
    cuts = {9, 100, 5000, len(data) - 1, len(data) - 8, len(data) - 30}
    cuts |= {len(data) * k // 17 for k in range(1, 17)}
    cuts |= {end for _, end, *_ in spans[:3]} | {end + 1 for _, end, *_ in spans[:3]}
    cuts |= {start + 20 for start, *_ in spans[1:3]}
    for cut in sorted(cuts):
        path = tmp_path / f"cut-{cut}.mcap"
        path.write_bytes(data[:cut])
        ref = reference(path)
        msgs, res = assert_same_as_reference(path, ref)
        complete = sum(n for _, end, n, *_ in spans if end <= cut)
        assert msgs == full[:complete], cut
        if cut < len(data) - 8:
            assert not res.finished and res.truncated, cut
        else:  # the footer is there, the closing magic is not
            assert res.finished and "magic" in res.truncated


def test_an_unchunked_file_and_cuts_of_it(source, tmp_path):
    path = tmp_path / "plain.mcap"
    ends = write(source, path, use_chunking=False)
    msgs, res = assert_same_as_reference(path)
    assert len(msgs) == len(source.messages) and res.finished
    data = path.read_bytes()
    for cut in (ends[0] - 3, ends[0], ends[10] + 7, ends[len(ends) // 2], ends[-1] - 1, ends[-1]):
        torn = tmp_path / f"plain-{cut}.mcap"
        torn.write_bytes(data[:cut])
        got, res = ours(torn)
        complete = sum(1 for e in ends if e <= cut)
        assert got == msgs[:complete], cut   # a torn last message is not yielded (StreamReader would)
        assert res.truncated and not res.finished
        ref = reference(torn)
        assert ref.messages[:complete] == got and ref.error is not None


# --- damaged files ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_a_corrupt_byte_in_a_chunk_ends_the_read_before_it(source, tmp_path, compression):
    path = tmp_path / "good.mcap"
    write(source, path, compression=compression)
    spans = chunk_spans(path)
    full, _ = ours(path)
    start, end, *_ = spans[3]
    before = sum(n for _, _, n, _, _ in spans[:3])
    data = bytearray(path.read_bytes())
    for where in (end - 40, (start + end) // 2, end - (end - start) // 3):
        bad = tmp_path / f"bad-{where}.mcap"
        damaged = bytearray(data)
        damaged[where] ^= 0x5A
        bad.write_bytes(damaged)
        msgs, res = assert_same_as_reference(bad)
        assert msgs == full[:before], where    # nothing of the damaged chunk, nothing after it
        assert not res.finished and "chunk" in res.truncated and f"byte {start}" in res.truncated


def test_a_corrupt_message_index_is_caught_by_the_data_crc(source, tmp_path):
    path = tmp_path / "crc.mcap"
    write(source, path, data_crcs=True)
    spans = chunk_spans(path)
    data = bytearray(path.read_bytes())
    data[spans[0][1] + 9 + 6 + 3] ^= 0xFF   # a time in the message index after the first chunk: no chunk CRC
    path.write_bytes(data)
    msgs, res = assert_same_as_reference(path)
    assert len(msgs) == len(source.messages)   # every message is there and sound; the file is not
    assert "data section CRC" in res.truncated and not res.finished


def test_what_is_not_mcap_is_a_read_error(tmp_path):
    with pytest.raises(RecordingReadError, match="cannot open"):
        next(read(tmp_path / "missing.mcap"))
    (tmp_path / "x.mcap").write_bytes(b"\x89MCAP")
    with pytest.raises(RecordingReadError, match="not an MCAP file"):
        next(read(tmp_path / "x.mcap"))


# --- recover ----------------------------------------------------------------------------------------------


def test_recover_output_opens_with_mcaps_indexed_reader(chunked, tmp_path):
    data = chunked.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    want, res = ours(cut)
    assert res.truncated and len(want) > 0
    result = recover(cut)
    assert result.messages == len(want) and not result.was_finished and result.truncated
    with open(result.output, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        stats = summary.statistics
        assert stats.message_count == len(want)
        assert stats.attachment_count == len(res.attachments) and stats.metadata_count == len(res.metadata)
        by_topic: dict[str, int] = {}
        for topic, *_ in want:
            by_topic[topic] = by_topic.get(topic, 0) + 1
        assert {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items() if n} == by_topic
        assert stats.message_start_time == min(m[2] for m in want)
        assert stats.message_end_time == max(m[2] for m in want)
        got = [(c.topic, s.name, m.log_time, m.publish_time, m.data)
               for s, c, m in reader.iter_messages(log_time_order=False)]
        assert got == want
    msgs, again = assert_same_as_reference(result.output)
    assert msgs == want and again.finished and not again.truncated
