"""Reading session recordings, finished or not, and recovering a killed one.

``read`` streams a file record by record with mcap's ``StreamReader``, so it works on a file without a
footer (a recorder killed with SIGKILL, a full disk): it yields every message of every complete chunk and
stops quietly at the first incomplete record, reporting how the file ended in ``ReadResult.truncated``.
``recover`` rewrites what ``read`` finds into a valid, indexed file.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from hil.recording.writer import LIBRARY


class RecordingReadError(ValueError):
    """The file is not an MCAP recording (or not readable at all)."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    def json(self):
        return json.loads(self.data)


@dataclass
class ReadResult:
    """What a complete pass over a file found (filled in as ``read`` goes)."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: int = 0
    finished: bool = False      # a footer was read: the file was closed properly
    truncated: str = ""         # why reading stopped early ("" if it did not)


def _open(path: str | Path):
    try:
        fh = open(path, "rb")  # noqa: SIM115 (closed by the caller's generator)
    except OSError as exc:
        raise RecordingReadError(f"cannot open {path}: {exc.strerror or exc}") from None
    magic = fh.read(8)
    fh.seek(0)
    if magic != b"\x89MCAP0\r\n":
        fh.close()
        raise RecordingReadError(f"{path} is not an MCAP file (no MCAP magic)")
    return fh


def read(path: str | Path, *, topics: Iterable[str] | None = None, result: ReadResult | None = None,
         include_attachments: bool = True) -> Iterator[RecordedMessage]:
    """Every message in file order (``topics``: only these). ``result`` collects schemas, channels,
    attachments, metadata and how the file ended."""
    wanted = set(topics) if topics is not None else None
    res = result if result is not None else ReadResult()
    fh = _open(path)
    try:
        reader = StreamReader(fh, skip_magic=False, validate_crcs=True)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except (McapError, EOFError, struct.error, zlib.error, ValueError, KeyError, RuntimeError) as exc:
                res.truncated = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                break
            except Exception as exc:  # a decompressor's own error on a torn chunk
                res.truncated = f"{type(exc).__name__}: {exc}"
                break
            if isinstance(rec, Message):
                ch = res.channels.get(rec.channel_id)
                if ch is None:
                    continue
                if wanted is None or ch.topic in wanted:
                    res.messages += 1
                    schema = res.schemas.get(ch.schema_id)
                    yield RecordedMessage(ch.topic, schema.name if schema else "", rec.log_time, rec.publish_time,
                                          rec.data)
            elif isinstance(rec, Channel):
                res.channels.setdefault(rec.id, rec)
            elif isinstance(rec, Schema):
                res.schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Attachment):
                if include_attachments:
                    res.attachments.append(rec)
            elif isinstance(rec, Metadata):
                res.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                res.finished = True
            elif isinstance(rec, DataEnd):
                pass
    finally:
        fh.close()


def scan(path: str | Path) -> ReadResult:
    """One pass over the file for its schemas, channels, attachments, metadata and message count."""
    res = ReadResult()
    for _ in read(path, result=res):
        pass
    return res


@dataclass(frozen=True)
class RecoverResult:
    source: Path
    output: Path
    messages: int
    channels: int
    attachments: int
    was_finished: bool
    truncated: str


def recover(source: str | Path, output: str | Path | None = None) -> RecoverResult:
    """Rewrite every complete chunk (and the attachments and metadata) of ``source`` into a valid file.

    ``output`` defaults to ``<source stem>.recovered.mcap`` beside it. The source is never modified."""
    source = Path(source)
    output = Path(output) if output is not None else source.with_name(source.stem + ".recovered.mcap")
    if output.resolve() == source.resolve():
        raise RecordingReadError("recover writes a new file: give an output path other than the source")
    res = ReadResult()
    tmp = output.with_name(output.name + ".part")
    try:
        with open(tmp, "wb") as fh:
            writer = Writer(fh, compression=CompressionType.ZSTD)
            writer.start(profile="", library=LIBRARY)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            seen_attachments = 0
            seen_metadata: set[str] = set()
            topic_ids: dict[str, int] = {}
            for msg in read(source, result=res):
                if msg.topic not in topic_ids:
                    _copy_new_headers(writer, res, schema_ids, channel_ids)
                    topic_ids = {res.channels[old].topic: new for old, new in channel_ids.items()}
                for att in res.attachments[seen_attachments:]:
                    writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
                seen_attachments = len(res.attachments)
                for name in res.metadata.keys() - seen_metadata:
                    writer.add_metadata(name, res.metadata[name])
                    seen_metadata.add(name)
                writer.add_message(channel_id=topic_ids[msg.topic], log_time=msg.log_time_ns,
                                   publish_time=msg.publish_time_ns, data=msg.data)
            _copy_new_headers(writer, res, schema_ids, channel_ids)
            for att in res.attachments[seen_attachments:]:
                writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
            for name in res.metadata.keys() - seen_metadata:
                writer.add_metadata(name, res.metadata[name])
            writer.finish()
        tmp.replace(output)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordingReadError(f"cannot write {output}: {exc.strerror or exc}") from None
    return RecoverResult(source, output, res.messages, len(res.channels), len(res.attachments), res.finished,
                         res.truncated)


def _copy_new_headers(writer: Writer, res: ReadResult, schema_ids: dict[int, int], channel_ids: dict[int, int]):
    for old_id, sch in res.schemas.items():
        if old_id not in schema_ids:
            schema_ids[old_id] = writer.register_schema(sch.name, sch.encoding, sch.data)
    for old_id, ch in res.channels.items():
        if old_id not in channel_ids:
            channel_ids[old_id] = writer.register_channel(ch.topic, ch.message_encoding,
                                                          schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
