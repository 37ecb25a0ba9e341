"""`hil record`: the session recorder, its own process on the bus and the Zenoh mesh, like CANape's recorder.

Sources are subscribed, never polled. One thread reads the bus (every frame, as any other node sees it, each
burst drained at once) and appends each burst to one bounded list (a deque: no lock, no wake-up of the
writer). The telemetry of ``hil.telemetry.topics.RECORDED``: ``hil record`` opens its Zenoh session with
timestamping on (``open_recorder_session``), so Zenoh stamps each sample with its receive time on its own
receive thread and queues it in a FIFO channel per topic; no Python runs per sample. (With a session of its
caller's, a callback per sample stamps it and appends it to the list, on a Python thread zenoh-python wakes
per sample.) The writer thread (the caller's, in ``run``) owns the MCAP file: once every ``batch_interval_s``
(20 ms) it wakes, takes the list and the channels, merged by receive time, and writes them (decode, JSON,
MCAP); it flushes every ``flush_interval_s`` and publishes ``RecorderStatus`` once a second. Every message
keeps the time it was received at, so the batching moves no recorded time. (A queue that woke the writer per
bus burst and per telemetry sample, 300 wake-ups a second, and a Python thread wake-up per sample cost more
CPU than the writing; benchmarks/bench_recorder.py.) The control loop of the services never waits for any
of it. A full list drops and counts (``dropped``, in messages); a disk error stops the file, is reported on
stderr, on ``hil/recorder/events`` and in the status, and the recorder stays up for a new Start.

Start, stop and markers come over ``hil/recorder/control`` (the dashboard's Record panel) or from the CLI.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import socket
import subprocess
import sys
import threading
import time
from base64 import b64encode
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

import can
import zenoh

from hil import argtypes
from hil.bus import BusError, add_bus_arguments, bus_config_from_args, open_bus
from hil.contract import VEHICLE_DBC, load_codec
from hil.core.codec import Codec, RxMonitor, RxStatus
from hil.proc import stop_on_signals
from hil.recording import format as F
from hil.recording.writer import RecordingDiskError, RecordingError, SessionWriter, WriterOptions
from hil.security import SecurityError, add_exposure_arguments, resolve_token, warn_exposed
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.session import beyond_loopback, build_config, open_config
from hil.telemetry.topics import CALIB_LIST, CALIB_LOG, EVENTS, RECORDED, RECORDER_CONTROL, RECORDER_STATUS, Topic

log = logging.getLogger(__name__)

_RAW, _TELEMETRY, _CONTROL, _ATTACH = range(4)
_BATCH_ITEMS = 2000  # items written per writer pass at most, so flush and status keep their cadence under a flood
# Samples a telemetry channel holds (a stamped session): 200 s of a 100 Hz topic if the writer stalls. A full
# channel makes the recorder's Zenoh receive thread wait, not drop: a writer stalled that long has failed anyway.
_TELEMETRY_FIFO = 20_000


def open_recorder_session(config_file: str | None = None, *, expose: str | None = None,
                          extra_connect=()) -> zenoh.Session:
    """The recorder's Zenoh session: the project's (hil.telemetry.session.build_config) with timestamping on, so
    Zenoh stamps every sample with its receive time (HLC, wall clock) on its own receive thread. The recorder
    then reads its telemetry from FIFO channels once per writer pass, without a Python callback per sample."""

    cfg = build_config("recorder", config_file=config_file, expose=expose, extra_connect=extra_connect)
    cfg.insert_json5("timestamping/enabled", "true")
    session = open_config(cfg)
    warn_exposed("hil record", [f"Zenoh {ep} (user/password authentication with the token)"
                                for ep in beyond_loopback(cfg)])
    return session


def _receive_time(item) -> int:
    return item[4]


@dataclass
class _ControlRequest:
    action: p.RecorderAction
    comment: str
    done: threading.Event = field(default_factory=threading.Event)
    reply: p.RecorderReply | None = None


def software_version() -> tuple[str, str]:
    """(package version, git hash of the checkout or '')."""
    try:
        version = importlib_metadata.version("hil4ws")
    except importlib_metadata.PackageNotFoundError:
        version = "0+unknown"
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5, check=False)
        git = out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        git = ""
    return version, git


class FrameChannels:
    """Writes one bus frame: ``/can/raw`` and, for a contract message, ``/can/<MESSAGE>`` with the verdict of
    this recorder's own receiver (an independent E2E check of every frame)."""

    def __init__(self, codec: Codec, channel_name: str = ""):
        self.codec = codec
        self.channel_name = channel_name
        self._rx = RxMonitor(codec)
        self._sender = {s.frame_id: s.sender.lower() for s in codec.specs.values()}
        self._channels = {s.frame_id: F.frame_channel(s) for s in codec.specs.values() if s.protected}
        self._signals = {s.frame_id: frozenset(g.name for g in s.signals) for s in codec.specs.values()}
        self._raw_templates: dict[tuple[int, bool, bool, bool], bytes] = {}  # /can/raw JSON per kind of frame

    def observe(self, frame_id: int, data: bytes, ts_ns: int, *, is_extended: bool = False) -> None:
        """Keep the E2E state current without writing (between two files)."""
        if not is_extended and frame_id in self._channels:
            self._rx.feed(frame_id, data, ts_ns)

    def _raw_template(self, key: tuple[int, bool, bool, bool]) -> bytes:
        frame_id, is_extended, is_error, is_rtr = key
        template = self._raw_templates[key] = F.raw_frame_template(
            frame_id=frame_id, is_extended=is_extended, is_error=is_error, is_rtr=is_rtr,
            sender="" if is_extended or is_error else self._sender.get(frame_id, ""), channel=self.channel_name)
        return template

    def write(self, writer: SessionWriter, frame_id: int, data: bytes, ts_ns: int, *, is_extended: bool = False,
              is_error: bool = False, is_rtr: bool = False, dlc: int | None = None) -> None:
        key = (frame_id, is_extended, is_error, is_rtr)
        template = self._raw_templates.get(key) or self._raw_template(key)
        # F.raw_frame_json, byte for byte (see F.raw_frame_template)
        writer.write(F.RAW_CHANNEL, ts_ns, template % (ts_ns, len(data) if dlc is None else dlc, b64encode(data)))
        # An error frame's ID holds error classes (hil.canerror), never a message's: /can/raw only.
        channel = None if is_extended or is_error else self._channels.get(frame_id)
        if channel is None:
            return
        result = self._rx.feed(frame_id, data, ts_ns)
        values = result.values
        if result.status is not RxStatus.OK:
            values = None
            with contextlib.suppress(Exception):  # show what a bad frame decodes to, if anything
                decoded = self.codec.db.decode_message(frame_id, data, decode_choices=False)
                names = self._signals[frame_id]  # the channel's signals: not the E2E counter and CRC
                values = {k: v for k, v in decoded.items() if k in names}
        writer.write(channel, ts_ns, F.frame_json(ts_ns, result.status.value, values))


class TelemetryChannels:
    """Writes one telemetry payload on its channel (``/calibration/log`` for the calibration log), events also
    on ``/log``, and each RunInfo as a ``run-<id>`` metadata record."""

    def __init__(self):
        self._channels: dict[str, F.Channel] = {}

    def write(self, writer: SessionWriter, topic: Topic, key: str, payload, log_ns: int) -> None:
        channel = self._channels.get(key)
        if channel is None:
            mcap_topic = F.CALIBRATION_TOPIC if topic is CALIB_LOG else F.telemetry_topic(key)
            channel = self._channels[key] = F.Channel(mcap_topic, f"hil4ws.{topic.payload.__name__}",
                                                      F.payload_schema(topic.payload))
        writer.write(channel, log_ns, F.payload_json(payload))
        if isinstance(payload, p.Event):
            writer.write(F.LOG_CHANNEL, log_ns, F.log_json(
                time_ns=log_ns, level=F.log_level_of_severity(payload.severity),
                message=f"{payload.code}: {payload.message}", name=payload.service))
        elif isinstance(payload, p.RunInfo):
            writer.set_metadata(f"run-{payload.run_id}", {
                k: str(v) for k, v in F.payload_dict(payload).items() if k != "timestamp_ns"})


class Recorder:
    """Records one bus and the telemetry mesh into rotating MCAP files (see module doc)."""

    def __init__(self, *, bus: can.BusABC | None, session: zenoh.Session | None, options: WriterOptions,
                 codec: Codec | None = None, channel_name: str = "", context: dict[str, str] | None = None,
                 queue_capacity: int = 200_000, clock_ns: Callable[[], int] = time.time_ns,
                 params_timeout_s: float = 1.0, on_error: Callable[[str], None] | None = None,
                 batch_interval_s: float = 0.02, stamped_session: bool = False):
        """``stamped_session``: ``session`` stamps samples on receipt (``open_recorder_session``); telemetry is
        then read from FIFO channels by the writer. Otherwise a callback per sample stamps it with ``clock_ns``."""
        self.bus = bus
        self.session = session
        self.codec = codec or load_codec()
        self.channel_name = channel_name
        self.clock_ns = clock_ns
        self.params_timeout_s = params_timeout_s
        self._on_error = on_error
        if not 0.001 <= batch_interval_s <= 0.1:
            raise ValueError(f"batch interval {batch_interval_s} s not in [0.001, 0.1]")
        self.batch_interval_s = batch_interval_s
        # Appended by the sources, popped by the writer: deque operations are atomic, so no lock and no wake-up.
        self._pending: collections.deque = collections.deque()
        self._capacity = queue_capacity
        self.stamped_session = stamped_session
        self._fifos: list[tuple[Topic, zenoh.Subscriber]] = []  # (topic, subscriber) of a stamped session
        self.dropped = 0
        self.markers = 0
        self.error = ""
        self._stop = threading.Event()
        version, git = software_version()
        session_meta = {"software": "hil4ws", "software_version": version, "git_hash": git,
                        "host": socket.gethostname(), "channel": channel_name, "dbc": VEHICLE_DBC.name}
        session_meta.update({k: str(v) for k, v in (context or {}).items()})
        self.writer = SessionWriter(options, metadata={F.METADATA_NAME: session_meta},
                                    attachments=[(F.DBC_ATTACHMENT, "text/x-dbc", Path(VEHICLE_DBC).read_bytes())],
                                    clock_ns=clock_ns)
        self.frames = FrameChannels(self.codec, channel_name)
        self.telemetry = TelemetryChannels()
        self._params_for: Path | None = None  # the file that holds the parameter pages of its start
        self._next_params_try_ns = 0
        self._params_query: threading.Thread | None = None
        self._subs: list = []
        self._threads: list[threading.Thread] = []
        self._server = None
        self._status_pub = None
        self._events_pub = None

    # ------------------------------------------------------------------------------------ sources
    def _enqueue(self, item) -> None:
        """Any thread. A full list drops the item and counts it."""
        if len(self._pending) < self._capacity:
            self._pending.append(item)
        else:
            self.dropped += 1

    def _bus_reader(self) -> None:
        bus, pending, clock_ns = self.bus, self._pending, self.clock_ns
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.1)
                if msg is None:
                    continue
                # Whatever else is already waiting goes over in the same hand-off (one append per burst).
                batch = [msg]
                while len(batch) < 256 and (more := bus.recv(0.0)) is not None:
                    batch.append(more)
            except (can.CanError, OSError, ValueError) as exc:
                self._report(f"bus receive failed: {exc}")
                time.sleep(0.5)
                continue
            if len(pending) < self._capacity:
                pending.append((_RAW, batch, clock_ns()))
            else:
                self.dropped += len(batch)

    def _subscribe(self) -> None:
        pending, clock_ns = self._pending, self.clock_ns
        for topic in RECORDED:
            key = topic.key_for("*") if topic.templated else topic.key
            if self.stamped_session:  # Zenoh stamps and queues; the writer drains each pass (_drain_telemetry)
                sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(_TELEMETRY_FIFO))
                self._subs.append(sub)
                self._fifos.append((topic, sub))
                continue

            # zenoh-python runs a Python callback on a thread of its own per subscriber, fed by a channel: a thread
            # wake-up per sample. (Calling it on Zenoh's receive thread, Callback(indirect=False), was no cheaper.)
            def callback(sample: zenoh.Sample, topic=topic) -> None:  # copy and go
                item = (_TELEMETRY, topic, str(sample.key_expr), sample.payload.to_bytes(), clock_ns())
                if len(pending) < self._capacity:
                    pending.append(item)
                else:
                    self.dropped += 1

            self._subs.append(self.session.declare_subscriber(key, callback))

    # -------------------------------------------------------------------------------------- control
    def _on_control(self, req: p.RecorderRequest) -> p.RecorderReply:  # rpc worker thread
        ctl = _ControlRequest(req.action, req.comment)
        self._enqueue((_CONTROL, ctl))
        if not ctl.done.wait(5.0):
            raise rpc.RequestRefused("the recorder did not act within 5 s (is its disk stalled?)")
        return ctl.reply

    def status(self) -> p.RecorderStatus:
        w = self.writer
        return p.RecorderStatus(
            timestamp_ns=time.monotonic_ns(), recording=w.is_open, path=str(w.path or ""), size_bytes=w.size_bytes,
            duration_s=w.duration_s, messages=w.messages, dropped=self.dropped, error=self.error,
            files=len(w.finished), markers=self.markers)

    def _act(self, ctl: _ControlRequest) -> None:
        accepted, reason = True, ""
        try:
            if ctl.action is p.RecorderAction.START:
                if not self.writer.is_open:
                    self.start_recording()
                else:
                    reason = "already recording"
            elif ctl.action is p.RecorderAction.STOP:
                if self.writer.is_open:
                    self.stop_recording()
                else:
                    reason = "not recording"
            elif ctl.action is p.RecorderAction.MARKER:
                if not self.writer.is_open:
                    accepted, reason = False, "not recording: a marker needs an open file"
                else:
                    self.marker(ctl.comment)
        except RecordingError as exc:
            accepted, reason = False, str(exc)
        ctl.reply = p.RecorderReply(timestamp_ns=time.monotonic_ns(), accepted=accepted, reason=reason,
                                    status=self.status())
        ctl.done.set()

    # ---------------------------------------------------------------------------------- recording
    def start_recording(self) -> Path:
        try:
            path = self.writer.open()
        except RecordingDiskError as exc:
            self._report(str(exc))
            self._publish_status()
            raise
        self.error = ""
        self._next_params_try_ns = 0
        self._try_attach_params()
        self._log(F.LogLevel.INFO, f"recording started: {path.name}", "recorder")
        self._publish_status()
        return path

    def stop_recording(self) -> Path | None:
        self._log(F.LogLevel.INFO, "recording stopped", "recorder")
        path = self.writer.close()
        if self.writer.failed:
            self._report(self.writer.failed)
        self._publish_status()
        return path

    def marker(self, comment: str) -> None:
        self.markers += 1
        self._log(F.LogLevel.INFO, f"marker {self.markers}: {comment}" if comment else f"marker {self.markers}",
                  "marker")

    def _log(self, level: F.LogLevel, message: str, name: str, time_ns: int | None = None) -> None:
        if self.writer.is_open:
            t = self.clock_ns() if time_ns is None else time_ns
            self._guard(lambda: self.writer.write(F.LOG_CHANNEL, t, F.log_json(time_ns=t, level=level,
                                                                                 message=message, name=name)))

    def _try_attach_params(self) -> None:
        """Attach both parameter pages once the controller answers (it may start after the recorder). The query
        runs on its own thread, so a slow controller never holds up writing and flushing."""
        # Each file (a rotation too) gets the pages of its own start, so it replays on its own.
        if self._params_for == self.writer.path or self.session is None or not self.writer.is_open:
            return
        now = time.monotonic_ns()
        if now < self._next_params_try_ns or (self._params_query is not None and self._params_query.is_alive()):
            return
        self._next_params_try_ns = now + 1_000_000_000
        self._params_query = threading.Thread(target=self._query_params, name="recorder-params", daemon=True)
        self._params_query.start()

    def _query_params(self) -> None:
        try:
            reply = rpc.call(self.session, CALIB_LIST, p.CalibListRequest(timestamp_ns=time.monotonic_ns()),
                             timeout_s=self.params_timeout_s)
        except (rpc.RemoteError, rpc.RequestTimeout, p.PayloadError):
            return
        except Exception:  # a closed session at shutdown
            return
        data = F.params_attachment(
            version=reply.version, working={i.name: i.working for i in reply.params},
            reference={i.name: i.reference for i in reply.params},
            specs=[{"index": i.index, "name": i.name, "unit": i.unit, "min": i.min, "max": i.max,
                    "default": i.default} for i in reply.params])
        self._enqueue((_ATTACH, data))

    # -------------------------------------------------------------------------------------- writing
    def _write_raws(self, msgs: list[can.Message], rx_ns: int) -> None:
        write, writer = self.frames.write, self.writer
        for msg in msgs:
            ts = msg.timestamp
            ts_ns = int(ts * 1e9) if ts and abs(ts * 1e9 - rx_ns) < 60e9 else rx_ns
            write(writer, msg.arbitration_id, bytes(msg.data), ts_ns, is_extended=msg.is_extended_id,
                  is_error=msg.is_error_frame, is_rtr=msg.is_remote_frame, dlc=msg.dlc)

    def _write_telemetry(self, topic: Topic, key: str, data: bytes, rx_ns: int) -> None:
        try:
            payload = topic.decode(data)
        except p.PayloadError as exc:
            self._log(F.LogLevel.WARNING, f"undecodable telemetry on {key}: {exc}", "recorder", rx_ns)
            return
        self.telemetry.write(self.writer, topic, key, payload, rx_ns)

    def _drain_telemetry(self, budget: int) -> list[tuple]:
        """The samples the telemetry channels hold (a stamped session), as list items, in receive-time order."""
        out: list[tuple] = []
        clock_ns = self.clock_ns
        for topic, sub in self._fifos:
            try_recv = sub.try_recv
            while len(out) < budget:
                try:
                    sample = try_recv()
                except Exception:  # zenoh's error type: an undeclared subscriber, a closed session
                    break
                if sample is None:
                    break
                ts = sample.timestamp  # set by Zenoh on receipt; a sender's own stamp if it sent one
                out.append((_TELEMETRY, topic, str(sample.key_expr) if topic.templated else topic.key,
                            sample.payload.to_bytes(), clock_ns() if ts is None else ts.get_time_as_ntp64().as_nanos()))
        if len(out) > 1:
            out.sort(key=_receive_time)
        return out

    def _take(self, budget: int) -> list:
        """Up to ``budget`` items of the list, the telemetry channels' samples merged in by receive time (a bus
        batch carries the time it was taken from the bus), so the file keeps the order of arrival."""
        pending = self._pending
        items = [pending.popleft() for _ in range(min(len(pending), budget))]
        samples = self._drain_telemetry(budget) if self._fifos else None
        if not samples:
            return items
        merged, i = [], 0
        for item in items:
            if item[0] == _RAW:
                while i < len(samples) and samples[i][4] <= item[2]:
                    merged.append(samples[i])
                    i += 1
            merged.append(item)
        merged.extend(samples[i:])
        return merged

    def _write_pass(self) -> None:
        """Write what arrived since the last pass."""
        for item in self._take(_BATCH_ITEMS):
            self._handle(item)

    def _handle(self, item) -> None:
        kind = item[0]
        if kind == _CONTROL:
            self._act(item[1])
            return
        if kind == _ATTACH:
            if self.writer.is_open and self._params_for != self.writer.path:
                self._guard(lambda: self.writer.add_attachment(F.PARAMS_ATTACHMENT, "application/json", item[1],
                                                               persistent=False))
                self._params_for = self.writer.path
            return
        if not self.writer.is_open:
            if kind == _RAW:  # keep the E2E state current between files, so a new file's verdicts are right
                for msg in item[1]:
                    if not msg.is_error_frame:
                        self.frames.observe(msg.arbitration_id, bytes(msg.data), item[2],
                                            is_extended=msg.is_extended_id)
            return
        if kind == _RAW:
            self._guard(lambda: self._write_raws(item[1], item[2]))
        elif kind == _TELEMETRY:
            self._guard(lambda: self._write_telemetry(*item[1:]))

    def _guard(self, fn):
        try:
            return fn()
        except RecordingDiskError as exc:
            self._report(str(exc))
            self._publish_status()
            return None

    def _report(self, message: str) -> None:
        if message == self.error:
            return
        self.error = message
        print(f"hil record: {message}", file=sys.stderr, flush=True)
        if self._on_error is not None:
            self._on_error(message)
        if self._events_pub is not None:
            with contextlib.suppress(Exception):
                self._events_pub.put(p.encode(p.Event(timestamp_ns=time.monotonic_ns(), service="recorder",
                                                      severity=p.Severity.ERROR, code="recorder_error",
                                                      message=message)))

    def _publish_status(self) -> None:
        if self._status_pub is not None:
            with contextlib.suppress(Exception):
                self._status_pub.put(p.encode(self.status()))

    # ------------------------------------------------------------------------------------------ run
    def open_sources(self) -> None:
        if self.bus is not None:
            t = threading.Thread(target=self._bus_reader, name="recorder-bus", daemon=True)
            t.start()
            self._threads.append(t)
        if self.session is not None:
            self._subscribe()
            self._server = rpc.Server(self.session, RECORDER_CONTROL, self._on_control)
            self._status_pub = self.session.declare_publisher(
                RECORDER_STATUS.key, congestion_control=RECORDER_STATUS.congestion, priority=RECORDER_STATUS.priority)
            self._events_pub = self.session.declare_publisher(
                EVENTS.key_for("recorder"), congestion_control=EVENTS.congestion, priority=EVENTS.priority)

    def run(self, stop: threading.Event, *, record: bool = True, duration_s: float | None = None,
            on_ready: Callable[[], None] | None = None) -> int:
        """Record until ``stop`` (or ``duration_s``); returns the number of messages written in all files."""
        self.open_sources()
        if record:
            self.start_recording()
        if on_ready is not None:
            on_ready()
        end = None if duration_s is None else time.monotonic() + duration_s
        next_status = time.monotonic() + 1.0
        interval = self.batch_interval_s
        next_pass = time.monotonic()
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                # One wake-up per interval (not per burst or sample): what arrived meanwhile is written at once.
                next_pass += interval
                delay = next_pass - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                else:  # behind (a flood, a slow disk): no sleep, and no catching up in a burst of passes
                    next_pass -= delay
                self._write_pass()
                if self.writer.is_open:
                    self._guard(self.writer.maybe_flush)
                    self._try_attach_params()
                if time.monotonic() >= next_status:
                    next_status += 1.0
                    self._publish_status()
        finally:
            self.close()
        return self.writer.total_messages

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        # What is still queued belongs to the file (the telemetry channels' samples too: taken before they go).
        rest = self._take(len(self._pending) + _TELEMETRY_FIFO * len(self._fifos))
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        if self._server is not None:
            self._server.close()
        rest.extend(self._pending)  # what came in meanwhile (a control request)
        self._pending.clear()
        for item in rest:  # written before the footer
            if item[0] == _CONTROL:
                item[1].reply = p.RecorderReply(timestamp_ns=time.monotonic_ns(), accepted=False,
                                                reason="the recorder is stopping", status=self.status())
                item[1].done.set()
            else:
                self._handle(item)
        if self.writer.is_open:
            self.stop_recording()
        self._publish_status()


# --------------------------------------------------------------------------------------------- command line
DEFAULT_DIRECTORY = "out/recordings"
GIL_SWITCH_INTERVAL_S = 0.0002  # Python's default is 5 ms


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a number") from None
    if not value > 0:
        raise ValueError(f"{text!r} must be > 0")
    return value


def add_arguments(parser) -> None:

    parser.add_argument("--out", default=DEFAULT_DIRECTORY, metavar="DIR", type=argtypes.output_dir,
                        help=f"directory for the MCAP files (default {DEFAULT_DIRECTORY})")
    parser.add_argument("--prefix", default="hil", help="file name prefix (default hil)")
    parser.add_argument("--split-size", type=argtypes.number(float, lo=0.01, hi=1e6, unit="MB"), metavar="MB",
                        help="start a new file after MB megabytes")
    parser.add_argument("--split-duration", type=argtypes.seconds, metavar="S", help="start a new file after S seconds")
    parser.add_argument("--duration", type=argtypes.seconds, metavar="S", help="stop after S seconds")
    parser.add_argument("--paused", action="store_true", help="wait for Start (dashboard Record panel) to record")
    parser.add_argument("--comment", default="", help="operator comment, stored in the file's metadata")
    parser.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"],
                        help="chunk compression (default zstd)")
    parser.add_argument("--flush-interval", type=argtypes.number(float, lo=0.01, hi=1.0, unit="s"), default=0.5,
                        metavar="S",
                        help="close the chunk and flush at least this often (default 0.5; at most 1)")
    parser.add_argument("--no-telemetry", action="store_true", help="record the bus only (no Zenoh session)")
    parser.add_argument("--zenoh-config", metavar="JSON5", help="Zenoh config file (default: loopback port plan)")

    add_exposure_arguments(parser, what="the Zenoh listen port")
    for name, help_ in (("manoeuvre", "manoeuvre"), ("strategy", "strategy"), ("speed", "speed in km/h"),
                        ("mu", "road adhesion")):
        parser.add_argument(f"--{name}", default="", help=f"session context for the metadata: {help_}")
    add_bus_arguments(parser)


def run(args) -> int:
    """`hil record`: prints ``READY <file>`` (or ``READY paused``) once it records, a summary line at the end."""

    try:
        resolve_token(args)  # before anything starts: --expose without a token is refused
    except SecurityError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    try:
        options = WriterOptions(
            directory=Path(args.out), prefix=args.prefix, compression=args.compression,
            flush_interval_s=args.flush_interval,
            split_size_bytes=None if args.split_size is None else int(_positive_float(str(args.split_size)) * 1e6),
            split_duration_s=None if args.split_duration is None else _positive_float(str(args.split_duration)))
        if args.duration is not None:
            _positive_float(str(args.duration))
    except ValueError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    try:
        handle = open_bus(bus_config_from_args(args, node_name="recorder"))
    except (BusError, ValueError) as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    session = None
    if not args.no_telemetry:
        try:
            session = open_recorder_session(args.zenoh_config, expose=args.expose,
                                            extra_connect=args.zenoh_connect)
        except Exception as exc:  # zenoh raises its own error type for a taken port
            handle.close()
            print(f"hil record: cannot open the Zenoh session: {exc}", file=sys.stderr)
            return 2
    context = {"bus_backend": handle.backend, "operator_comment": args.comment,
               "start_time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    context.update({k: getattr(args, k) for k in ("manoeuvre", "strategy", "speed", "mu") if getattr(args, k)})
    recorder = Recorder(bus=handle.bus, session=session, options=options, channel_name=args.channel, context=context,
                        stamped_session=session is not None)
    # A writer pass holds the GIL for a batch; a bus burst arriving meanwhile is stamped (the local bus stamps in
    # Python) once the bus thread has the GIL, which a waiting thread takes after at most this interval.
    sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))

    def ready() -> None:
        where = recorder.writer.path if recorder.writer.is_open else "paused"
        print(f"READY {where}", flush=True)

    try:
        if not args.paused:
            try:
                Path(args.out).mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                print(f"hil record: cannot create {args.out}: {exc.strerror or exc}", file=sys.stderr)
                return 2
        total = recorder.run(stop, record=not args.paused, duration_s=args.duration, on_ready=ready)
    except RecordingError as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 1
    finally:
        handle.close()
        if session is not None:
            session.close()
    files = [str(f) for f in recorder.writer.finished]
    print(json.dumps({"files": files, "messages": total, "dropped": recorder.dropped, "error": recorder.error}))
    return 1 if recorder.error and not files else 0
