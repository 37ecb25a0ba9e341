"""`hil export`: a recording's raw frames through python-can's writers, its decoded signals as tables or MF4.

Raw formats (every frame on ``/can/raw``, with its recorded bus timestamp):

* ``candump``: ``candump -L`` log through ``can.CanutilsLogWriter`` (``canplayer``, ``log2asc``, python-can's
  ``LogReader`` read it). The interface name is the recorded channel if it looks like a CAN interface
  (``vcan0``, ``can1``, ``slcan0``: a Linux interface name ending in a digit), else ``can0``; ``--channel``
  sets it.
* ``asc``: Vector ASC through ``can.ASCWriter``, its ``date`` header the first frame's time (python-can writes
  the export's wall-clock time there; the ASC reader takes absolute times from it).
* ``blf``: Vector BLF through ``can.BLFWriter``.
* ``mf4``: ASAM MDF 4, the bus log through ``can.MF4Writer`` (``can.MF4Reader`` reads it back) and in the same
  file one channel group per decoded DBC message (the signals with their DBC units and value descriptions,
  built as the tables below are) and the calibration log: ``hil.recording.mf4``. It needs asammdf, the ``mf4``
  extra, which ``./dev test`` installs beside the venv so that ``import can`` does not load it (see there).

Table formats (``csv``, ``parquet`` via pyarrow), built from the decoded ``/can/<MESSAGE>`` topics:

* columns: ``time_s``, then one per signal of each E2E-protected message of the recording's own DBC (the
  ``vehicle.dbc`` attachment; the installed contract if the file has none), named ``MESSAGE.Signal``, messages
  in CAN-ID order, signals in DBC order (the CRC and alive counter are not signals here). ``--e2e`` adds a
  ``MESSAGE.e2e`` column (the recorder's verdict) after each message's signals. Parquet fields carry the
  DBC unit as field metadata.
* rows: **one per bus cycle**. A row takes the next frame of every message; it is closed when a message that
  is already in it arrives again. With the stack's schedule (the plant's sensor frames, then the controller's
  answer about 1 ms later, every 10 ms) a row is cycle k's plant frames together with the controller's answer
  to them: the inputs and the outputs of one control step side by side, 100 rows a second, ready to plot.
  ``time_s`` is the bus time of the row's first frame, in seconds from the recording's first message. A
  message missing from a cycle (a lost frame) leaves its cells empty (null in Parquet): nothing is
  forward-filled, so a gap shows as a gap. A frame that failed its E2E check still shows what it decoded to
  (``--e2e`` tells which).

``--topic`` restricts either kind to some ``/can/<MESSAGE>`` topics (raw formats: those messages' frames, by
their DBC IDs; mf4: those frames and decoded groups, ``/can/raw`` alone the bus log only); ``--start``/``--end``
to a window in seconds from the recording's first message.

Errors are one line and exit 2: an input that is missing or not MCAP, an output that cannot be written, a
recording without the topics the format needs. Output is written to a hidden ``.part`` file beside the target
and renamed when complete, so a failed export leaves nothing behind. A recording that was not finished
(SIGKILL, full disk) exports up to its last complete chunk, with a note.

Speed: the file is read by ``hil.recording.reader.Walker`` (``read``'s walker: file order, a torn or damaged
chunk ends the pass quietly), chunk by chunk so the time window can end the pass early; frames and signals are
decoded with msgspec.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import re
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import can
import cantools
from rich.console import Console
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn

from hil import argtypes
from hil.contract import load_codec
from hil.core.codec import Codec
from hil.core.numbers import counted
from hil.recording import format as F
from hil.recording import mf4
from hil.recording.reader import MAGIC, ReadResult, RecordedMessage, RecordingReadError, Walker

_OFFSET = argtypes.number(float, lo=0, hi=10**7, unit="s", what="a number of seconds")

FORMATS = ("candump", "asc", "blf", "csv", "parquet", "mf4")
RAW_FORMATS = ("candump", "asc", "blf", "mf4")
TABLE_FORMATS = ("csv", "parquet")
EXTENSIONS = {"candump": ".log", "asc": ".asc", "blf": ".blf", "mf4": ".mf4", "csv": ".csv",
              "parquet": ".parquet"}
TIME_COLUMN = "time_s"
DEFAULT_CHANNEL = "can0"
EXIT_ERROR = 2


class ExportError(Exception):
    """Something the user can fix: the message says what (exit 2)."""


def add_arguments(parser) -> None:
    parser.add_argument("file", help="MCAP recording")
    parser.add_argument("--format", required=True, choices=FORMATS, help="output format")
    parser.add_argument("-o", "--output",
                        help="output file (default: FILE with the format's extension)")
    parser.add_argument("--topic", action="append", metavar="T",
                        help="only this /can/<MESSAGE> topic (or message name; repeatable): raw formats export "
                             "its frames, tables its columns")
    parser.add_argument("--start", type=_OFFSET, metavar="S", help="from S seconds after the recording's start")
    parser.add_argument("--end", type=_OFFSET, metavar="S", help="up to S seconds after the recording's start")
    parser.add_argument("--channel", metavar="NAME",
                        help="raw formats: the interface name to write (default: the recorded channel if it is "
                             f"a CAN interface name such as vcan0, else {DEFAULT_CHANNEL})")
    parser.add_argument("--e2e", action="store_true",
                        help="tables: add a MESSAGE.e2e verdict column per message (mf4: a channel)")


# --- the recording, as export reads it --------------------------------------------------------------------


@dataclass
class _Scan:
    """One pass over the recording (``hil.recording.reader.Walker``) yielding the ``RecordedMessage`` s of the
    wanted topics in file order.

    As ``reader.read``, it needs no footer: it stops quietly at the first incomplete or damaged record and
    says why in ``truncated``. ``t0_ns`` is the log time of the file's first message (any topic); ``window``
    (seconds from it) filters on log time, and the pass ends at the first chunk that starts after it."""

    path: Path
    topics: Callable[[str], bool] | None = None    # which topics to yield (None: all)
    window: tuple[float | None, float | None] = (None, None)
    on_progress: Callable[[int], None] | None = None
    keep_attachments: tuple[str, ...] = (F.DBC_ATTACHMENT,)
    t0_ns: int | None = None
    result: ReadResult = field(default_factory=ReadResult)
    _lo: int = -1
    _hi: int = 1 << 64

    @property
    def finished(self) -> bool:
        return self.result.finished

    @property
    def truncated(self) -> str:
        return self.result.truncated

    @property
    def attachments(self) -> dict[str, bytes]:
        return {a.name: a.data for a in self.result.attachments}

    def size(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0

    def __iter__(self) -> Iterator[RecordedMessage]:
        walker = Walker(self.path, topics=self.topics, result=self.result,
                        attachments=self.keep_attachments.__contains__)
        progress = self.on_progress
        lo, hi = self._lo, self._hi
        for block in walker.blocks():
            if self.t0_ns is not None and block.start_ns > hi and block.is_chunk:
                return  # the window is over (chunks are in time order)
            for m in block:
                if self.t0_ns is None:
                    lo, hi = self._set_t0(walker.first_log_ns)
                if lo <= m.log_time_ns <= hi:
                    yield m
            if self.t0_ns is None and walker.first_log_ns is not None:
                lo, hi = self._set_t0(walker.first_log_ns)
            if progress is not None and block.is_chunk:
                progress(walker.position)
        if progress is not None:
            progress(walker.position)

    def _set_t0(self, log_ns: int) -> tuple[int, int]:
        """The file's first log time is known: the window in log times, (lo, hi)."""
        self.t0_ns = log_ns
        start_s, end_s = self.window
        if start_s is not None:
            self._lo = log_ns + round(start_s * 1e9)
        if end_s is not None:
            self._hi = log_ns + round(end_s * 1e9)
        return self._lo, self._hi

    def topics_seen(self) -> set[str]:
        return {c.topic for c in self.result.channels.values()}


# --- what the recording's DBC says -----------------------------------------------------------------------


def _codec(scan: _Scan, notes: list[str]) -> Codec:
    """The recording's DBC, else the installed one."""
    text = scan.attachments.get(F.DBC_ATTACHMENT)
    codec = None
    if text is not None:
        try:
            codec = Codec(cantools.database.load_string(text.decode(), database_format="dbc", strict=True))
        except Exception as exc:
            notes.append(f"the recording's {F.DBC_ATTACHMENT} does not load ({type(exc).__name__}: {exc}); "
                         "using the installed contract")
    else:
        notes.append(f"the recording has no {F.DBC_ATTACHMENT} attachment; using the installed contract")
    if codec is None:
        codec = load_codec()
    return codec


def _protected(codec: Codec):
    """The E2E-protected message specs in CAN-ID order: the messages with a ``/can/<MESSAGE>`` topic."""
    return sorted((s for s in codec.specs.values() if s.protected), key=lambda s: s.frame_id)


def _specs(scan: _Scan, notes: list[str]):
    return _protected(_codec(scan, notes))


def _is_frame_topic(topic: str) -> bool:
    return topic.startswith(F.FRAME_TOPIC_PREFIX) and topic != F.RAW_TOPIC


def _message_name(topic: str) -> str:
    return topic[len(F.FRAME_TOPIC_PREFIX):] if topic.startswith(F.FRAME_TOPIC_PREFIX) else topic.lstrip("/")


def _selected_specs(specs, topics: list[str] | None):
    if not topics:
        return specs
    by_name = {s.name: s for s in specs}
    out = []
    for t in topics:
        name = _message_name(t)
        if name not in by_name:
            raise ExportError(f"--topic {t}: not a /can/<MESSAGE> topic of this recording's DBC "
                              f"(messages: {', '.join(by_name)})")
        if by_name[name] not in out:
            out.append(by_name[name])
    return out


def _check_topics(topics: list[str] | None, fmt: str) -> None:
    for t in topics or ():
        if t == F.CALIBRATION_TOPIC and fmt == "mf4":
            raise ExportError(f"--topic {t}: an MF4 export always holds the calibration log (its own channel "
                              "group); select /can/<MESSAGE> or /can/raw topics, or none")
        if t.startswith("/") and not t.startswith(F.FRAME_TOPIC_PREFIX):
            raise ExportError(f"--topic {t}: only /can/<MESSAGE> topics export (telemetry, logs and the "
                              "calibration log: `hil mcap cat`)")
        if t == F.RAW_TOPIC and fmt in TABLE_FORMATS:
            raise ExportError(f"--topic {t}: tables are built from the decoded /can/<MESSAGE> topics")


# --- raw frames -------------------------------------------------------------------------------------------


_IFNAME = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,14}")


def interface_name(recorded: str) -> str:
    """The recorded channel if it is a plausible CAN interface name (ends in a digit), else ``can0``."""
    return recorded if _IFNAME.fullmatch(recorded) and recorded[-1].isdigit() else DEFAULT_CHANNEL


class _AscWriter(can.ASCWriter):
    """``can.ASCWriter`` whose ``date`` and ``Begin Triggerblock`` headers are the recording's time (python-can
    writes the export's wall-clock time in ``date``), with the measurement starting on the whole millisecond the
    headers can hold, so reading with absolute timestamps gives the bus times back to the microsecond."""

    def __init__(self, file, start_ns: int):
        self._start_s = (start_ns - start_ns % 1_000_000) / 1e9
        self._start_dt = datetime.fromtimestamp(self._start_s)
        super().__init__(file)

    def _format_header_datetime(self, dt: datetime) -> str:
        # python-can writes the milliseconds unpadded (".5" for 5 ms, which readers take as 500 ms)
        d = self._start_dt
        return d.strftime(f"%a %b %d %H:%M:%S.{d.microsecond // 1000:03d} %Y")

    def log_event(self, message: str, timestamp: float | None = None) -> None:
        if not self.header_written:
            self.header_written = True
            self.started = self.last_timestamp = self._start_s
            self.file.write(f"Begin Triggerblock {self._format_header_datetime(self._start_dt)}\n")
            super().log_event("Start of measurement", self._start_s)
        super().log_event(message, timestamp)


def _message(frame: F.RawFrame, ts_ns: int, channel) -> can.Message:
    return can.Message(timestamp=ts_ns / 1e9, arbitration_id=frame.id, is_extended_id=frame.is_extended,
                       is_error_frame=frame.is_error, is_remote_frame=frame.is_rtr,
                       dlc=len(frame.data) if frame.dlc is None else frame.dlc, data=frame.data,
                       is_fd=len(frame.data) > 8, channel=channel, check=False)


class _RawFrames:
    """The ``/can/raw`` messages into a raw format's writer, opened at the first frame's bus time unless ``open``
    came first; ``ids``: only frames with these IDs (None: all)."""

    def __init__(self, fmt: str, tmp: Path, ids: set[int] | None, channel: str | None):
        self.fmt, self.tmp, self.ids, self.fixed = fmt, tmp, ids, channel
        self.names: dict[str, str] = {}
        self.writer = None
        self.frames = self.skipped = 0

    def open(self, start_ns: int):
        if self.writer is None:
            self.writer = _open_raw_writer(self.fmt, self.tmp, start_ns)
        return self.writer

    def add(self, m: RecordedMessage) -> None:
        try:
            frame = F.decode_raw_frame(m.data)
        except F.RawFrameError:
            self.skipped += 1
            return
        if self.ids is not None and frame.id not in self.ids:
            return
        ts_ns = frame.timestamp_ns or m.log_time_ns
        chan = self.fixed or self.names.get(frame.channel)
        if chan is None:
            chan = self.names[frame.channel] = interface_name(frame.channel)
        writer = self.writer or self.open(ts_ns)
        if self.fmt == "mf4" and writer.batches(frame):
            writer.add(ts_ns, frame, can.util.channel2int(chan) or 0)
        else:
            writer.on_message_received(_message(frame, ts_ns, chan))
        self.frames += 1

    def finish(self, scan: _Scan, notes: list[str]):
        """After the pass: the writer, opened now if no frame was selected."""
        if F.RAW_TOPIC not in scan.topics_seen():
            raise ExportError(f"{scan.path} has no {F.RAW_TOPIC} channel: it recorded no CAN frames "
                              f"({_what_is_there(scan)})")
        if self.writer is None:
            notes.append("no frames in the selection: the file holds none")
        return self.open(scan.t0_ns or time.time_ns())

    def abort(self) -> None:
        if self.writer is not None:
            with contextlib.suppress(Exception):
                self.writer.stop()

    def stop(self, notes: list[str]) -> dict:
        self.writer.stop()
        if self.skipped:
            notes.append(f"{self.skipped} {F.RAW_TOPIC} messages were not CAN frames and were skipped")
        fixed = {self.fixed} if self.fixed else set()
        return {"frames": self.frames, "channels": sorted(set(self.names.values()) | fixed)}


def _export_raw(scan: _Scan, fmt: str, tmp: Path, args, notes: list[str]) -> dict:
    wanted = [t for t in args.topic or () if t != F.RAW_TOPIC]
    # the DBC comes first in the file: the scan reads it before the first frame
    stream = _peek(scan) if wanted else iter(scan)
    ids = {s.frame_id for s in _selected_specs(_specs(scan, notes), wanted)} if wanted else None
    raw = _RawFrames(fmt, tmp, ids, args.channel)
    try:
        for m in stream:
            raw.add(m)
        raw.finish(scan, notes)
    except BaseException:
        raw.abort()
        raise
    return raw.stop(notes)


def _export_mf4(scan: _Scan, tmp: Path, args, notes: list[str]) -> dict:
    """The bus log as the raw formats write it; in the same MDF the decoded messages as the tables take them and
    the calibration log (``hil.recording.mf4``)."""
    stream = _peek(scan)  # reads the DBC attachment at the file's start
    codec = _codec(scan, notes)
    protected = _protected(codec)
    wanted = [t for t in args.topic or () if t != F.RAW_TOPIC]
    specs = [] if args.topic and not wanted else _selected_specs(protected, wanted)
    raw = _RawFrames("mf4", tmp, {s.frame_id for s in specs} if wanted else None, args.channel)
    rest = mf4.Decoded(specs, protected, codec.db, e2e=args.e2e, open_log=raw.open)
    try:
        for m in stream:
            if m.topic == F.RAW_TOPIC:
                raw.add(m)
            else:
                rest.add(m)
        rest.write(raw.finish(scan, notes))
    except BaseException:
        raw.abort()
        raise
    if specs and not any(_is_frame_topic(t) for t in scan.topics_seen()):
        notes.append(f"no decoded /can/<MESSAGE> topics: the message groups are empty ({_what_is_there(scan)})")
    _decoded_notes(notes, rest.unknown, rest.bad)
    return {**raw.stop(notes), **rest.counts()}


def _what_is_there(scan: _Scan) -> str:
    topics = f"topics: {', '.join(sorted(scan.topics_seen())) or 'none'}"
    if scan.truncated:
        return f"{topics} in its complete chunks; the file was not finished: {scan.truncated}"
    return topics


def _peek(scan: _Scan) -> Iterator[RecordedMessage]:
    """Start the scan (so attachments before the first message are read) and give back the whole stream."""
    it = iter(scan)
    first = next(it, None)
    if first is None:
        return iter(())

    def chain():
        yield first
        yield from it

    return chain()


def _open_raw_writer(fmt: str, tmp: Path, start_ns: int):
    if fmt == "candump":
        return can.CanutilsLogWriter(tmp, channel=DEFAULT_CHANNEL)
    if fmt == "asc":
        return _AscWriter(tmp, start_ns)
    if fmt == "blf":
        return can.BLFWriter(tmp)
    return mf4.BusLog(tmp, start_ns)


# --- decoded signals as a table --------------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    columns: list[str]
    units: list[str]
    e2e_columns: set[int]
    by_topic: dict[str, tuple[int, tuple[tuple[str, int], ...], int | None]]  # bit, (signal, column)s, e2e col


def _layout(specs, with_e2e: bool) -> _Layout:
    columns, units, e2e_cols, by_topic = [TIME_COLUMN], ["s"], set(), {}
    for i, spec in enumerate(specs):
        sigs = []
        for sig in spec.signals:
            sigs.append((sig.name, len(columns)))
            columns.append(f"{spec.name}.{sig.name}")
            units.append(sig.unit)
        e2e = None
        if with_e2e:
            e2e = len(columns)
            e2e_cols.add(e2e)
            columns.append(f"{spec.name}.e2e")
            units.append("")
        by_topic[F.frame_topic(spec.name)] = (1 << i, tuple(sigs), e2e)
    return _Layout(columns, units, e2e_cols, by_topic)


class _CsvSink:
    def __init__(self, path: Path, layout: _Layout):
        self._fh = open(path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (closed in close)
        self._w = csv.writer(self._fh, lineterminator="\n")
        self._w.writerow(layout.columns)
        self.add = self._w.writerow

    def close(self) -> None:
        self._fh.close()


class _ParquetSink:
    ROWS_PER_GROUP = 65536

    def __init__(self, path: Path, layout: _Layout, source: str):
        import pyarrow as pa  # why: pyarrow only for --format parquet (0.3 s)
        import pyarrow.parquet as pq  # why: as above

        self._pa = pa
        fields = [pa.field(name, pa.string() if i in layout.e2e_columns else pa.float64(),
                           metadata={"unit": unit} if unit else None)
                  for i, (name, unit) in enumerate(zip(layout.columns, layout.units, strict=True))]
        self._schema = pa.schema(fields, metadata={"source": source, "rows": "one per bus cycle (hil export)"})
        self._writer = pq.ParquetWriter(str(path), self._schema, compression="zstd")
        self._rows: list[list] = []
        self.add = self._rows.append

    def _flush(self) -> None:
        if not self._rows:
            return
        columns = list(zip(*self._rows, strict=True))
        self._rows.clear()
        arrays = [self._pa.array(col, type=f.type) for col, f in zip(columns, self._schema, strict=True)]
        self._writer.write_batch(self._pa.record_batch(arrays, schema=self._schema))

    def maybe_flush(self) -> None:
        if len(self._rows) >= self.ROWS_PER_GROUP:
            self._flush()

    def close(self) -> None:
        self._flush()
        self._writer.close()


def _decoded_notes(notes: list[str], unknown: Counter, bad: int) -> None:
    if unknown:
        notes.append(f"topics not in the DBC's protected messages, left out: {', '.join(sorted(unknown))}")
    if bad:
        notes.append(f"{bad} messages were not JSON objects and were skipped")


def _export_table(scan: _Scan, fmt: str, tmp: Path, args, notes: list[str]) -> dict:
    stream = _peek(scan)  # reads the DBC attachment at the file's start
    specs = _specs(scan, notes)
    layout = _layout(_selected_specs(specs, args.topic), args.e2e)
    known = {F.frame_topic(s.name) for s in specs}
    by_topic = layout.by_topic
    width = len(layout.columns)
    sink = _CsvSink(tmp, layout) if fmt == "csv" else _ParquetSink(tmp, layout, scan.path.name)
    flush = getattr(sink, "maybe_flush", None)
    add = sink.add
    frame_values = F.frame_values
    unknown: Counter = Counter()
    row: list | None = None
    seen = 0
    rows = frames = bad = 0
    t0 = None
    try:
        for m in stream:
            lay = by_topic.get(m.topic)
            if lay is None:
                if m.topic not in known:  # a message left out by --topic is not unknown
                    unknown[m.topic] += 1
                continue
            if (got := frame_values(m.data, m.log_time_ns)) is None:
                bad += 1
                continue
            ts_ns, doc = got
            if t0 is None:
                t0 = scan.t0_ns
            bit, sigs, e2e = lay
            if row is None or seen & bit:
                if row is not None:
                    add(row)
                    rows += 1
                    if flush is not None:
                        flush()
                row = [None] * width
                row[0] = (ts_ns - t0) / 1e9
                seen = 0
            seen |= bit
            get = doc.get
            for name, col in sigs:
                row[col] = get(name)
            if e2e is not None:
                row[e2e] = get("e2e")
            frames += 1
        if row is not None:
            add(row)
            rows += 1
    except BaseException:
        with contextlib.suppress(Exception):
            sink.close()
        raise
    sink.close()
    if not any(_is_frame_topic(t) for t in scan.topics_seen()):
        raise ExportError(f"{scan.path} has no decoded /can/<MESSAGE> topics: nothing to tabulate "
                          f"({_what_is_there(scan)})")
    _decoded_notes(notes, unknown, bad)
    return {"rows": rows, "frames": frames, "columns": width}


# --- the command -----------------------------------------------------------------------------------------


def _output_path(args, source: Path, fmt: str) -> Path:
    out = Path(args.output) if args.output else source.with_suffix(EXTENSIONS[fmt])
    if out.exists() and out.is_dir():
        raise ExportError(f"cannot write {out}: it is a directory")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ExportError(f"cannot write {out}: {'no directory' if not parent.exists() else 'not a directory'} "
                          f"{parent}")
    with contextlib.suppress(OSError):
        if source.exists() and out.resolve() == source.resolve():
            raise ExportError(f"the output {out} is the recording itself: give another -o")
    return out


def _progress(scan: _Scan, enabled: bool):
    if not enabled:
        return contextlib.nullcontext()

    progress = Progress(TextColumn("export"), BarColumn(), DownloadColumn(), TimeRemainingColumn(),
                        console=Console(stderr=True), transient=True)
    task = progress.add_task("export", total=scan.size() or None)
    scan.on_progress = lambda pos: progress.update(task, completed=pos)
    return progress


def export(source: str | Path, fmt: str, output: str | Path | None = None, *, topics: list[str] | None = None,
           start_s: float | None = None, end_s: float | None = None, channel: str | None = None,
           e2e: bool = False, progress: bool = False, notes: list[str] | None = None) -> tuple[Path, dict]:
    """Export ``source`` as ``fmt``; returns the written file and counts. Raises ExportError or
    RecordingReadError (both with a message for the user)."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}: choose from {', '.join(FORMATS)}")
    notes = notes if notes is not None else []
    args = _Args(output, topics, start_s, end_s, channel, e2e)
    _check_topics(topics, fmt)
    if start_s is not None and (start_s < 0 or not math.isfinite(start_s)):
        raise ExportError(f"--start {start_s}: a time in seconds from the recording's start, >= 0")
    if end_s is not None and (not math.isfinite(end_s) or (start_s is not None and end_s < start_s)):
        raise ExportError(f"--end {end_s}: must not be before --start")
    if channel is not None and not _IFNAME.fullmatch(channel):
        raise ExportError(f"--channel {channel!r}: an interface name such as can0 (letters, digits, _ . -)")
    if fmt == "mf4" and (why := mf4.load_asammdf()):
        raise ExportError(why)
    if fmt == "parquet":
        try:
            import pyarrow  # noqa: F401  # why: only to say it is missing before anything is written
        except ImportError:
            raise ExportError("--format parquet needs pyarrow, which is not installed: pip install pyarrow") from None
    src = _readable(Path(source))  # before anything is created: a bad input leaves no file behind
    scan = _Scan(src, topics=_SCAN_TOPICS.get(fmt, F.RAW_TOPIC.__eq__), window=(start_s, end_s))
    out = _output_path(args, src, fmt)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.part")
    try:
        with _progress(scan, progress):
            if fmt in TABLE_FORMATS:
                counts = _export_table(scan, fmt, tmp, args, notes)
            elif fmt == "mf4":
                counts = _export_mf4(scan, tmp, args, notes)
            else:
                counts = _export_raw(scan, fmt, tmp, args, notes)
        os.replace(tmp, out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if scan.truncated:
        notes.append(f"the recording was not finished ({scan.truncated}): exported up to its last complete chunk")
    return out, counts


_SCAN_TOPICS: dict[str, Callable[[str], bool]] = {
    "csv": _is_frame_topic, "parquet": _is_frame_topic,
    "mf4": lambda t: t.startswith(F.FRAME_TOPIC_PREFIX) or t == F.CALIBRATION_TOPIC,
}


@dataclass(frozen=True)
class _Args:
    output: str | Path | None
    topic: list[str] | None
    start: float | None
    end: float | None
    channel: str | None
    e2e: bool


def _readable(src: Path) -> Path:
    try:
        with open(src, "rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        raise RecordingReadError(f"cannot open {src}: {exc.strerror or exc}") from None
    if magic != MAGIC:
        raise RecordingReadError(f"{src} is not an MCAP file (no MCAP magic)")
    return src


def run(args) -> int:
    notes: list[str] = []
    t = time.perf_counter()
    try:
        out, counts = export(args.file, args.format, args.output, topics=args.topic, start_s=args.start,
                             end_s=args.end, channel=args.channel, e2e=args.e2e, progress=sys.stderr.isatty(),
                             notes=notes)
    except (ExportError, RecordingReadError) as exc:
        print(f"hil export: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("hil export: interrupted; nothing written", file=sys.stderr)
        return 130
    except Exception as exc:
        if os.environ.get("HIL_DEBUG"):
            raise
        print(f"hil export: failed: {type(exc).__name__}: {exc} (HIL_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
    for note in notes:
        print(f"hil export: note: {note}", file=sys.stderr)
    what = f"{counts['rows']} rows x {counts['columns']} columns" if "rows" in counts else f"{counts['frames']} frames"
    if "messages" in counts:
        what += (f", {counted(counts['messages'], 'message group')} ({counted(counts['samples'], 'sample')}), "
                 f"{counted(counts['calibration'], 'calibration change')}")
    print(f"hil export: {what} -> {out} ({time.perf_counter() - t:.2f} s)")
    return 0
