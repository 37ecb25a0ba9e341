"""`hil replay FILE --to dashboard`: a recording's telemetry back onto the Zenoh mesh, for the dashboard.

Every channel of the file that maps to a topic of ``hil.telemetry.topics.RECORDED`` (``/hil/plant/state`` ->
``hil/plant/state``, ``/hil/<service>/health`` -> ``hil/<service>/health``, ..., and ``/calibration/log`` ->
``hil/controller/calib/log``) is published again on its key with its topic's congestion control and priority,
at the recorded relative timing (log times) times ``speed``. CAN channels and ``/log`` stay in the file:
``--to bus`` is for frames. ``ReplayStatus`` goes out on ``hil/replay/status`` at 5 Hz (and after every
action), and ``hil/replay/control`` serves pause, resume, seek, speed and status (the dashboard's timeline).

**Timestamps.** Each payload's ``timestamp_ns`` is replaced by this process's ``time.monotonic_ns()`` at the
moment it is published, so receive time minus ``timestamp_ns`` is still the telemetry lag (replayer ->
dashboard) and the dashboard's lag figures stay meaningful. The recorded value is the recording host's
monotonic clock of another boot and means nothing here. ``t_ns`` (the stack's own clock) and every other field
travel as recorded.

**The timeline** is the file's: position 0 is its first message (of any channel) and the duration runs to its
last one, as ``hil mcap info`` and Foxglove show it. A seek publishes each state topic's last sample before the
target at once, so a paused dashboard shows the moment sought. At the end ``run`` publishes a last status
(``finished``) and returns, and the dashboard's replay marker goes; with ``loop`` it starts again until ``stop``.

**Memory and long files.** Nothing is held beyond one chunk. A session of an hour is about 0.6 GB of MCAP and
8.6 million messages (measured on a session_sim recording: 170 kB and 2400 messages per second, CAN frames
~2200 of them) of which 720 000 are telemetry; kept in memory even as MessagePack that would be some 350 MB,
and a full read before the first sample would take from about 15 s (``hil.recording.reader``) to a minute
(mcap's ``StreamReader``). Instead ``RecordingIndex`` walks the file's top-level records once, reading only each
record's 9-byte header and each chunk's time range and seeking over the rest (for an hour: some 7200 chunks and
their message indexes, about 16 records per chunk): a list of (offset, first and last log time) per chunk.
The recorder closes a chunk every 0.5 s, so playing decompresses one chunk at a time and a seek decompresses the
one or two chunks around the target. Channel records live inside the chunks: a finished file lists them all
again in its summary, which the walk reads; for a file without summary (a killed recorder) the chunks a seek
jumps over are scanned for their channel records first.

A killed recorder's file plays up to its last complete chunk (the walk stops at the first incomplete record, a
chunk that fails its CRC or does not decompress ends the recording there); a file that is not MCAP at all raises
``RecordingReadError``.

**Keeping up.** A state sample (100 Hz plant and controller state) that is more than ``late_drop_s`` (0.5 s of
wall time) behind its schedule is skipped and counted (``ReplayStats.skipped``): the dashboard shows only the
newest, and at high ``speed`` the replay keeps its timeline instead of falling ever further behind. Health,
events, run info and calibration changes are never skipped.

Threads: the caller's thread (``run``) owns the file, the clock and the publishers; the rpc worker only queues a
control request and waits for the player's reply. ``status()`` may be read from any thread.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import io
import json
import logging
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel as McapChannel
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk, get_chunk_data_stream

from hil.recording import format as F
from hil.recording.reader import RecordingReadError
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.topics import CALIB_LOG, RECORDED, REPLAY_CONTROL, REPLAY_STATUS, Kind, Topic

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
STATUS_PERIOD_S = 1.0 / REPLAY_STATUS.rate_hz
MAX_SPEED = 1000.0
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_CHUNK_TIMES = struct.Struct("<QQ")  # message_start_time, message_end_time
_MAX_WAIT_S = 0.05  # the longest the player sleeps without looking at stop and control requests


def telemetry_target(mcap_topic: str) -> tuple[Topic, str] | None:
    """(topic, Zenoh key) a recorded channel is published on, or None for channels that are not telemetry."""
    if mcap_topic == F.CALIBRATION_TOPIC:
        return CALIB_LOG, CALIB_LOG.key
    key = F.zenoh_key_of(mcap_topic)
    for topic in RECORDED:
        if topic.templated:
            head, tail = topic.key.split("{service}")
            if key.startswith(head) and key.endswith(tail) and len(key) > len(head) + len(tail):
                try:
                    return topic, topic.key_for(key[len(head):len(key) - len(tail)])
                except ValueError:
                    return None
        elif key == topic.key:
            return topic, key
    return None


# === the index ================================================================================================


@dataclass(frozen=True, slots=True)
class ChunkRef:
    offset: int    # of the chunk record in the file
    start_ns: int  # log time of its first and last message
    end_ns: int


class RecordingIndex:
    """Chunk offsets and time ranges of an MCAP file, from one walk over its record headers (see module doc)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.chunks: list[ChunkRef] = []
        self.channels: dict[int, str] = {}  # channel id -> MCAP topic
        self.finished = False               # the file has its footer (and a summary with every channel)
        self.truncated = ""                 # why the walk stopped before a footer ("" if it did not)
        try:
            self._fh = open(self.path, "rb")  # noqa: SIM115 (closed in close())
        except OSError as exc:
            raise RecordingReadError(f"cannot open {path}: {exc.strerror or exc}") from None
        try:
            self._walk()
        except BaseException:
            self._fh.close()
            raise
        timed = [c for c in self.chunks if c.end_ns >= c.start_ns > 0]
        self.start_ns = min((c.start_ns for c in timed), default=0)
        self.end_ns = max((c.end_ns for c in timed), default=0)
        # The first chunk that may hold a message at or after t is the first whose running-max end reaches t.
        self._max_end: list[int] = []
        top = 0
        for c in self.chunks:
            top = max(top, c.end_ns)
            self._max_end.append(top)
        self._channels_scanned = len(self.chunks) if self.finished else 0  # chunks 0..n-1 absorbed

    def _walk(self) -> None:
        fh = self._fh
        size = fh.seek(0, io.SEEK_END)
        fh.seek(0)
        if fh.read(8) != MCAP_MAGIC:
            raise RecordingReadError(f"{self.path} is not an MCAP file (no MCAP magic)")
        pos = 8
        while True:
            if pos + _RECORD_HEAD.size > size:
                self.truncated = (f"no footer: the file ends at byte {pos}" if pos == size
                                  else f"incomplete record header at byte {pos}")
                return
            fh.seek(pos)
            opcode, length = _RECORD_HEAD.unpack(fh.read(_RECORD_HEAD.size))
            body = pos + _RECORD_HEAD.size
            if body + length > size:
                self.truncated = f"incomplete record (opcode 0x{opcode:02x}) at byte {pos}"
                return
            if opcode == Opcode.CHUNK:
                if length < _CHUNK_TIMES.size:
                    self.truncated = f"malformed chunk at byte {pos}"
                    return
                start, end = _CHUNK_TIMES.unpack(fh.read(_CHUNK_TIMES.size))
                self.chunks.append(ChunkRef(pos, start, end))
            elif opcode == Opcode.CHANNEL:  # top level: before the first chunk, or the summary's copies
                with contextlib.suppress(Exception):
                    ch = McapChannel.read(ReadDataStream(io.BytesIO(fh.read(length))))
                    self.channels.setdefault(ch.id, ch.topic)
            elif opcode == Opcode.FOOTER:
                self.finished = True
                return
            pos = body + length

    @property
    def duration_ns(self) -> int:
        return max(0, self.end_ns - self.start_ns)

    def telemetry_channels(self) -> dict[int, tuple[Topic, str]]:
        """Channel id -> (topic, key) for the channels known so far that carry telemetry."""
        out = {}
        for cid, name in self.channels.items():
            target = telemetry_target(name)
            if target is not None:
                out[cid] = target
        return out

    def chunk_at(self, t_ns: int) -> int:
        """Index of the first chunk that may hold a message logged at or after ``t_ns`` (len(chunks) if none)."""
        return bisect.bisect_left(self._max_end, t_ns)

    def _read_chunk(self, i: int) -> Chunk:
        ref = self.chunks[i]
        self._fh.seek(ref.offset)
        opcode, length = _RECORD_HEAD.unpack(self._fh.read(_RECORD_HEAD.size))
        if opcode != Opcode.CHUNK:
            raise McapError(f"no chunk at byte {ref.offset}")
        return Chunk.read(ReadDataStream(io.BytesIO(self._fh.read(length))))

    def _absorb_channels(self, upto: int) -> None:
        """Read the channel records of chunks [scanned, upto) (a file without summary defines them in there)."""
        while self._channels_scanned < upto:
            i = self._channels_scanned
            stream, n = get_chunk_data_stream(self._read_chunk(i), validate_crc=True)
            while stream.count < n:
                opcode, length = stream.read1(), stream.read8()
                if opcode == Opcode.CHANNEL:
                    ch = McapChannel.read(stream)
                    self.channels.setdefault(ch.id, ch.topic)
                else:
                    stream.read(length)
            self._channels_scanned = i + 1

    def messages(self, i: int) -> list[Message]:
        """The messages of chunk ``i`` in file order (its channel records go to ``channels``).

        Raises McapError (or a decompressor's error) for a chunk that fails its CRC or does not decompress."""
        self._absorb_channels(i)
        out = []
        for rec in breakup_chunk(self._read_chunk(i), validate_crc=True):
            if isinstance(rec, Message):
                out.append(rec)
            elif isinstance(rec, McapChannel):
                self.channels.setdefault(rec.id, rec.topic)
        self._channels_scanned = max(self._channels_scanned, i + 1)
        return out

    def cut(self, i: int, reason: str) -> None:
        """Chunk ``i`` is unreadable: the recording ends before it."""
        del self.chunks[i:]
        del self._max_end[i:]
        self._channels_scanned = min(self._channels_scanned, i)
        self.truncated = reason
        timed = [c for c in self.chunks if c.end_ns >= c.start_ns > 0]
        self.end_ns = max((c.end_ns for c in timed), default=self.start_ns)

    def close(self) -> None:
        self._fh.close()


# === the player ==============================================================================================


@dataclass
class ReplayStats:
    """What a replay did; ``to_json()`` is the one line ``hil replay --to dashboard`` prints at the end."""

    path: str
    messages: int = 0        # published (preview samples after a seek included)
    loops: int = 0           # times it wrapped around to the start (--loop)
    duration_s: float = 0.0  # the recording's
    skipped: int = 0         # state samples skipped because the replay was behind (see module doc)
    decode_errors: int = 0   # recorded messages that did not convert back to their payload type
    finished: bool = False   # reached the end (False: stopped before)
    truncated: str = ""      # the file ended early (a killed recorder): why
    wall_s: float = 0.0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), separators=(",", ":"))


@dataclass
class _Request:
    request: p.ReplayRequest
    done: threading.Event = field(default_factory=threading.Event)
    reply: p.ReplayReply | None = None


class _Target:
    __slots__ = ("key", "publisher", "topic")

    def __init__(self, topic: Topic, key: str, publisher: zenoh.Publisher):
        self.topic, self.key, self.publisher = topic, key, publisher


class TelemetryReplayer:
    """Plays one recording's telemetry onto ``session`` (see the module doc). ``run(stop)`` plays it."""

    def __init__(self, path: str | Path, session: zenoh.Session, *, speed: float = 1.0, loop: bool = False,
                 start_paused: bool = False, late_drop_s: float = 0.5,
                 clock_ns: Callable[[], int] = time.monotonic_ns):
        _check_speed(speed)
        self.index = RecordingIndex(path)
        try:
            if self.index.finished and not self.index.telemetry_channels():
                raise RecordingReadError(f"{path} has no telemetry channels (recorded with --no-telemetry?)")
        except BaseException:
            self.index.close()
            raise
        self.session = session
        self.loop = loop
        self.late_drop_ns = int(late_drop_s * 1e9)
        self._clock = clock_ns
        self.stats = ReplayStats(path=str(Path(path).resolve()), duration_s=self.index.duration_ns / 1e9,
                                 truncated=self.index.truncated)
        self._lock = threading.Lock()  # guards the fields status() reads, and the request queue
        self._requests: deque[_Request] = deque()
        self._wake = threading.Event()
        self._speed = float(speed)
        self._paused = bool(start_paused)
        self._anchor_pos_ns = 0      # recording position (ns from start) at _anchor_wall_ns
        self._anchor_wall_ns = clock_ns()
        self._next_pos_ns: int | None = None  # position of the next message to publish (None: at the end)
        self._finished = False
        self._closing = False
        self._targets: dict[int, _Target | None] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._decode_warned: set[str] = set()
        # cursor
        self._chunk = 0
        self._msgs: list[Message] = []
        self._mi = 0
        self._skip_before_ns = self.index.start_ns
        self._server: rpc.Server | None = None
        self._status_pub: zenoh.Publisher | None = None

    # --- the clock (call with the lock held) ---------------------------------------------------------------
    def _clock_pos_ns(self, now_ns: int) -> int:
        if self._paused or self._finished:
            return self._anchor_pos_ns
        return self._anchor_pos_ns + int((now_ns - self._anchor_wall_ns) * self._speed)

    def _reanchor(self, pos_ns: int, now_ns: int) -> None:
        self._anchor_pos_ns = max(0, min(pos_ns, self.index.duration_ns))
        self._anchor_wall_ns = now_ns

    def status(self) -> p.ReplayStatus:
        """The replay's state now (any thread)."""
        now = self._clock()
        with self._lock:
            pos = self._clock_pos_ns(now)
            if self._finished:
                pos = self.index.duration_ns
            elif self._next_pos_ns is not None and not self._paused:
                pos = min(pos, max(self._next_pos_ns, self._anchor_pos_ns))  # never ahead of what is published
            pos = max(0, min(pos, self.index.duration_ns))
            return p.ReplayStatus(timestamp_ns=now, path=self.stats.path, position_s=pos / 1e9,
                                  duration_s=self.index.duration_ns / 1e9, speed=self._speed, paused=self._paused,
                                  finished=self._finished, messages=self.stats.messages)

    # --- control (rpc worker thread) -------------------------------------------------------------------------
    def _on_control(self, req: p.ReplayRequest) -> p.ReplayReply:
        if req.action is p.ReplayAction.STATUS:
            return p.ReplayReply(timestamp_ns=self._clock(), accepted=True, reason="", status=self.status())
        r = _Request(req)
        with self._lock:
            if self._closing:
                raise rpc.RequestRefused("the replay is ending")
            self._requests.append(r)
        self._wake.set()
        if not r.done.wait(5.0):
            raise rpc.RequestRefused("the replayer did not act within 5 s")
        return r.reply

    def _act(self, r: _Request) -> None:  # player thread
        req, now = r.request, self._clock()
        accepted, reason = True, ""
        with self._lock:
            pos = self._clock_pos_ns(now)
            if req.action is p.ReplayAction.PAUSE:
                if self._paused:
                    reason = "already paused"
                self._reanchor(self._visible_pos_ns(pos), now)
                self._paused = True
            elif req.action is p.ReplayAction.RESUME:
                if not self._paused:
                    reason = "not paused"
                self._reanchor(self._anchor_pos_ns if self._paused else pos, now)
                self._paused = False
            elif req.action is p.ReplayAction.SPEED:
                try:
                    _check_speed(req.speed)
                except ValueError as exc:
                    accepted, reason = False, str(exc)
                else:
                    self._reanchor(self._anchor_pos_ns if self._paused else self._visible_pos_ns(pos), now)
                    self._speed = float(req.speed)
        if req.action is p.ReplayAction.SEEK:
            if not math.isfinite(req.position_s):
                accepted, reason = False, f"seek position {req.position_s} is not a number"
            else:
                target = int(req.position_s * 1e9)
                if not 0 <= target <= self.index.duration_ns:
                    reason = f"clamped to [0, {self.index.duration_ns / 1e9:.3f}] s"
                self._seek(target)
        r.reply = p.ReplayReply(timestamp_ns=self._clock(), accepted=accepted, reason=reason, status=self.status())
        r.done.set()
        self._publish_status()

    def _visible_pos_ns(self, clock_pos: int) -> int:
        if self._next_pos_ns is None:
            return clock_pos
        return min(clock_pos, max(self._next_pos_ns, self._anchor_pos_ns))

    # --- the file cursor (player thread) ----------------------------------------------------------------------
    def _load(self, i: int) -> bool:
        """Make chunk ``i`` current; False at the end of the (readable part of the) file."""
        if i < len(self.index.chunks):
            try:
                self._msgs = self.index.messages(i)
            except Exception as exc:  # CRC, a torn chunk, the decompressor's own errors
                reason = f"chunk {i} unreadable: {type(exc).__name__}: {exc}"
                log.warning("replay %s: %s; the recording ends there", self.index.path, reason)
                with self._lock:  # status() reads the duration
                    self.index.cut(i, reason)
                    self.stats.truncated = reason
                    self.stats.duration_s = self.index.duration_ns / 1e9
            else:
                self._chunk, self._mi = i, 0
                return True
        self._chunk, self._msgs, self._mi = len(self.index.chunks), [], 0
        return False

    def _peek(self) -> tuple[Message, _Target] | None:
        """The next telemetry message to publish, or None at the end; skips what is not telemetry."""
        while True:
            while self._mi < len(self._msgs):
                msg = self._msgs[self._mi]
                if msg.log_time >= self._skip_before_ns:
                    target = self._target(msg.channel_id)
                    if target is not None:
                        return msg, target
                self._mi += 1
            if not self._load(self._chunk + 1):
                return None

    def _target(self, channel_id: int) -> _Target | None:
        if channel_id in self._targets:
            return self._targets[channel_id]
        name = self.index.channels.get(channel_id)
        found = telemetry_target(name) if name is not None else None
        target = None
        if found is not None:
            topic, key = found
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = self.session.declare_publisher(
                    key, congestion_control=topic.congestion, priority=topic.priority, express=topic.express)
            target = _Target(topic, key, pub)
        if name is not None:
            self._targets[channel_id] = target
        return target

    def _seek(self, target_ns: int) -> None:
        """Move to ``target_ns`` from the start; publish each state key's latest sample before it (a preview,
        so a paused dashboard shows the moment sought)."""
        idx = self.index
        target_ns = max(0, min(target_ns, idx.duration_ns))
        t_abs = idx.start_ns + target_ns
        first = max(0, idx.chunk_at(t_abs) - 1)
        latest: dict[str, tuple[Message, _Target]] = {}
        self._skip_before_ns = idx.start_ns
        ok = self._load(first)
        while ok:
            while self._mi < len(self._msgs) and self._msgs[self._mi].log_time < t_abs:
                msg = self._msgs[self._mi]
                target = self._target(msg.channel_id)
                if target is not None and target.topic.kind is Kind.STATE:
                    latest[target.key] = (msg, target)
                self._mi += 1
            nxt_chunk = self._chunk + 1
            if self._mi < len(self._msgs) or nxt_chunk >= len(idx.chunks) or idx.chunks[nxt_chunk].start_ns >= t_abs:
                break
            ok = self._load(self._chunk + 1)
        self._skip_before_ns = t_abs
        with self._lock:
            self._finished = False
            self._reanchor(target_ns, self._clock())
        self._refresh_next()
        for msg, target in latest.values():
            self._publish(msg, target)

    def _refresh_next(self) -> tuple[Message, _Target] | None:
        """Peek the next message (file I/O: outside the lock) and note its position for status()."""
        nxt = self._peek()
        with self._lock:
            self._next_pos_ns = None if nxt is None else nxt[0].log_time - self.index.start_ns
        return nxt

    # --- publishing (player thread) ---------------------------------------------------------------------------
    def _publish(self, msg: Message, target: _Target) -> None:
        try:
            payload = F.payload_from_json(msg.data, target.topic.payload)
            payload = msgspec.structs.replace(payload, timestamp_ns=self._clock())
            data = p.encode(payload)
        except (ValueError, TypeError, msgspec.ValidationError) as exc:
            self.stats.decode_errors += 1
            if target.key not in self._decode_warned:
                self._decode_warned.add(target.key)
                log.warning("replay: a recorded %s on %s does not convert back (%s); such messages are skipped",
                            target.topic.payload.__name__, target.key, exc)
            return
        try:
            target.publisher.put(data)
        except Exception as exc:  # a closing session must not kill the player
            log.warning("replay: put on %s failed: %s", target.key, exc)
            return
        with self._lock:
            self.stats.messages += 1

    def _publish_status(self) -> None:
        if self._status_pub is not None:
            with contextlib.suppress(Exception):
                self._status_pub.put(p.encode(self.status()))

    # --- run ---------------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event | None = None, *, on_ready: Callable[[], None] | None = None) -> ReplayStats:
        stop = stop or threading.Event()
        t0 = time.monotonic()
        idx = self.index
        self._status_pub = self.session.declare_publisher(
            REPLAY_STATUS.key, congestion_control=REPLAY_STATUS.congestion, priority=REPLAY_STATUS.priority)
        self._server = rpc.Server(self.session, REPLAY_CONTROL, self._on_control)
        try:
            self._load(0)
            with self._lock:
                self._reanchor(0, self._clock())
            self._refresh_next()
            self._publish_status()
            if on_ready is not None:
                on_ready()
            next_status = time.monotonic() + STATUS_PERIOD_S
            while not stop.is_set():
                self._wake.clear()
                while True:
                    with self._lock:
                        r = self._requests.popleft() if self._requests else None
                    if r is None:
                        break
                    self._act(r)
                mono = time.monotonic()
                if mono >= next_status:
                    self._publish_status()
                    next_status = max(next_status + STATUS_PERIOD_S, mono)
                wait_s = max(0.0, min(_MAX_WAIT_S, next_status - mono))
                with self._lock:
                    paused = self._paused
                if paused:
                    self._wake.wait(wait_s)
                    continue
                nxt = self._refresh_next()
                if nxt is None:  # the end
                    if self.loop and idx.chunks:
                        self.stats.loops += 1
                        self._seek(0)
                        continue
                    with self._lock:
                        self._finished = True
                        self._next_pos_ns = None
                    self.stats.finished = True
                    break
                msg, target = nxt
                due = msg.log_time - idx.start_ns
                now = self._clock()
                with self._lock:
                    pos = self._clock_pos_ns(now)
                    speed = self._speed
                if due > pos:
                    self._wake.wait(min(wait_s, (due - pos) / speed / 1e9))
                    continue
                if target.topic.kind is Kind.STATE and (pos - due) / speed > self.late_drop_ns:
                    self.stats.skipped += 1
                else:
                    self._publish(msg, target)
                self._mi += 1
        finally:
            self._close()
            self.stats.wall_s = time.monotonic() - t0
        return self.stats

    def _close(self) -> None:
        with self._lock:
            self._closing = True
            pending = list(self._requests)
            self._requests.clear()
        for r in pending:
            r.reply = p.ReplayReply(timestamp_ns=self._clock(), accepted=False, reason="the replay is ending",
                                    status=self.status())
            r.done.set()
        self._publish_status()  # the last word: finished (or where it was stopped)
        if self._server is not None:
            self._server.close()
        for pub in [*self._publishers.values(), self._status_pub]:
            if pub is not None:
                with contextlib.suppress(Exception):
                    pub.undeclare()
        self._publishers.clear()
        self.index.close()


def _check_speed(speed: float) -> None:
    if not (isinstance(speed, int | float) and math.isfinite(speed) and 0 < speed <= MAX_SPEED):
        raise ValueError(f"speed {speed!r} not in (0, {MAX_SPEED:g}]")


def replay_to_dashboard(path: str | Path, session: zenoh.Session, *, speed: float = 1.0, loop: bool = False,
                        stop: threading.Event | None = None, start_paused: bool = False) -> ReplayStats:
    """Publish the recording's telemetry on its Zenoh keys with the recorded timing until the end (or ``stop``;
    with ``loop`` until ``stop``), serving ``hil/replay/control`` and publishing ``hil/replay/status``.

    Raises RecordingReadError if ``path`` is not a readable MCAP recording, ValueError for a bad ``speed``."""
    return TelemetryReplayer(path, session, speed=speed, loop=loop, start_paused=start_paused).run(stop)
