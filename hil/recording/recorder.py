"""`hil record`: the session recorder, its own process on the bus and the Zenoh mesh, like CANape's recorder.

Sources are subscribed, never polled: one thread reads the bus (every frame, as any other node sees it), Zenoh
callbacks copy the telemetry of ``hil.telemetry.topics.RECORDED``; both only append to one bounded queue. The
writer thread (the caller's, in ``run``) owns the MCAP file: it decodes, encodes JSON, writes, flushes every
``flush_interval_s`` and publishes ``RecorderStatus`` once a second. The control loop of the services never
waits for any of it. A full queue drops and counts (``dropped``); a disk error stops the file, is reported
on stderr, on ``hil/recorder/events`` and in the status, and the recorder stays up for a new Start.

Start, stop and markers come over ``hil/recorder/control`` (the dashboard's Record panel) or from the CLI.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

import can
import zenoh

from hil.contract import VEHICLE_DBC, load_codec
from hil.core.codec import Codec, RxMonitor, RxStatus
from hil.recording import format as F
from hil.recording.writer import RecordingDiskError, RecordingError, SessionWriter, WriterOptions
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.topics import CALIB_LIST, CALIB_LOG, EVENTS, RECORDED, RECORDER_CONTROL, RECORDER_STATUS, Topic

log = logging.getLogger(__name__)

_RAW, _TELEMETRY, _CONTROL, _ATTACH = range(4)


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

    def observe(self, frame_id: int, data: bytes, ts_ns: int, *, is_extended: bool = False) -> None:
        """Keep the E2E state current without writing (between two files)."""
        if not is_extended and frame_id in self._channels:
            self._rx.feed(frame_id, data, ts_ns)

    def write(self, writer: SessionWriter, frame_id: int, data: bytes, ts_ns: int, *, is_extended: bool = False,
              is_error: bool = False, is_rtr: bool = False, dlc: int | None = None) -> None:
        writer.write(F.RAW_CHANNEL, ts_ns, F.raw_frame_json(
            timestamp_ns=ts_ns, frame_id=frame_id, data=data, is_extended=is_extended, is_error=is_error,
            is_rtr=is_rtr, dlc=dlc, sender="" if is_extended else self._sender.get(frame_id, ""),
            channel=self.channel_name))
        channel = None if is_extended else self._channels.get(frame_id)
        if channel is None:
            return
        result = self._rx.feed(frame_id, data, ts_ns)
        values = result.values
        if result.status is not RxStatus.OK:
            values = None
            with contextlib.suppress(Exception):  # show what a bad frame decodes to, if anything
                values = self.codec.db.decode_message(frame_id, data, decode_choices=False)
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
                 params_timeout_s: float = 1.0, on_error: Callable[[str], None] | None = None):
        self.bus = bus
        self.session = session
        self.codec = codec or load_codec()
        self.channel_name = channel_name
        self.clock_ns = clock_ns
        self.params_timeout_s = params_timeout_s
        self._on_error = on_error
        self._queue: queue.Queue = queue.Queue(maxsize=queue_capacity)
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
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def _bus_reader(self) -> None:
        bus = self.bus
        while not self._stop.is_set():
            try:
                msg = bus.recv(0.1)
            except (can.CanError, OSError, ValueError) as exc:
                self._report(f"bus receive failed: {exc}")
                time.sleep(0.5)
                continue
            if msg is None:
                continue
            # Whatever else is already waiting goes over in the same hand-off (one queue operation per burst).
            batch = [msg]
            while len(batch) < 256 and (more := bus.recv(0.0)) is not None:
                batch.append(more)
            self._enqueue((_RAW, batch, self.clock_ns()))

    def _subscribe(self) -> None:
        for topic in RECORDED:
            key = topic.key_for("*") if topic.templated else topic.key

            def callback(sample: zenoh.Sample, topic=topic) -> None:  # Zenoh thread: copy and go
                self._enqueue((_TELEMETRY, topic, str(sample.key_expr), sample.payload.to_bytes(), self.clock_ns()))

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
        for msg in msgs:
            self._write_raw(msg, rx_ns)

    def _write_raw(self, msg: can.Message, rx_ns: int) -> None:
        ts = msg.timestamp
        ts_ns = int(ts * 1e9) if ts and abs(ts * 1e9 - rx_ns) < 60e9 else rx_ns
        self.frames.write(self.writer, msg.arbitration_id, bytes(msg.data), ts_ns, is_extended=msg.is_extended_id,
                          is_error=msg.is_error_frame, is_rtr=msg.is_remote_frame, dlc=msg.dlc)

    def _write_telemetry(self, topic: Topic, key: str, data: bytes, rx_ns: int) -> None:
        try:
            payload = topic.decode(data)
        except p.PayloadError as exc:
            self._log(F.LogLevel.WARNING, f"undecodable telemetry on {key}: {exc}", "recorder", rx_ns)
            return
        self.telemetry.write(self.writer, topic, key, payload, rx_ns)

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
                    self.frames.observe(msg.arbitration_id, bytes(msg.data), item[2], is_extended=msg.is_extended_id)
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
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                try:
                    item = self._queue.get(timeout=0.05)
                except queue.Empty:
                    item = None
                n = 0
                while item is not None:
                    self._handle(item)
                    n += 1
                    if n >= 2000:  # flush and status keep their cadence under a flood
                        break
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        item = None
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
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        if self._server is not None:
            self._server.close()
        # What is still queued belongs to the file: write it before the footer.
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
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


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a number") from None
    if not value > 0:
        raise ValueError(f"{text!r} must be > 0")
    return value


def add_arguments(parser) -> None:
    from hil.bus import add_bus_arguments

    parser.add_argument("--out", default=DEFAULT_DIRECTORY, metavar="DIR",
                        help=f"directory for the MCAP files (default {DEFAULT_DIRECTORY})")
    parser.add_argument("--prefix", default="hil", help="file name prefix (default hil)")
    parser.add_argument("--split-size", type=float, metavar="MB", help="start a new file after MB megabytes")
    parser.add_argument("--split-duration", type=float, metavar="S", help="start a new file after S seconds")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--paused", action="store_true", help="wait for Start (dashboard Record panel) to record")
    parser.add_argument("--comment", default="", help="operator comment, stored in the file's metadata")
    parser.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"],
                        help="chunk compression (default zstd)")
    parser.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                        help="close the chunk and flush at least this often (default 0.5; at most 1)")
    parser.add_argument("--no-telemetry", action="store_true", help="record the bus only (no Zenoh session)")
    parser.add_argument("--zenoh-config", metavar="JSON5", help="Zenoh config file (default: loopback port plan)")
    for name, help_ in (("manoeuvre", "manoeuvre"), ("strategy", "strategy"), ("speed", "speed in km/h"),
                        ("mu", "road adhesion")):
        parser.add_argument(f"--{name}", default="", help=f"session context for the metadata: {help_}")
    add_bus_arguments(parser)


def run(args) -> int:
    """`hil record`: prints ``READY <file>`` (or ``READY paused``) once it records, a summary line at the end."""
    from hil.bus import BusError, bus_config_from_args, open_bus
    from hil.proc import stop_on_signals  # SIGHUP too, and a closed stdout is no error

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
        handle = open_bus(bus_config_from_args(args))
    except (BusError, ValueError) as exc:
        print(f"hil record: {exc}", file=sys.stderr)
        return 2
    session = None
    if not args.no_telemetry:
        from hil.telemetry.session import open_session

        try:
            session = open_session("recorder", config_file=args.zenoh_config)
        except Exception as exc:  # zenoh raises its own error type for a taken port
            handle.close()
            print(f"hil record: cannot open the Zenoh session: {exc}", file=sys.stderr)
            return 2
    context = {"bus_backend": handle.backend, "operator_comment": args.comment,
               "start_time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    context.update({k: getattr(args, k) for k in ("manoeuvre", "strategy", "speed", "mu") if getattr(args, k)})
    recorder = Recorder(bus=handle.bus, session=session, options=options, channel_name=args.channel, context=context)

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
