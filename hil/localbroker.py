"""The local bus broker: one thread, one selector, every client a node of one bus (protocol: hil.localwire).

Two kinds of bus:

- **instant** (bit rate 0): every frame a client writes is relayed at once, whole and in the order the broker
  read it, to every other node (and echoed to its sender only if it asked). No wire time, no arbitration, no
  errors: what lockstep runs and the evaluation use, so that their results stay bit for bit the same.
- **timed** (bit rate > 0): the frames go into hil.core.canbus's TimedBus, a bit-timed classic CAN bus with a
  transmit FIFO per node, arbitration and fault confinement. The loop wakes at the model's next event and
  delivers each frame at its end-of-frame time, stamped with it; the sender gets its frame back confirmed;
  bus errors and state changes reach the nodes concerned as SocketCAN error frames (hil.canerror).

Beside the bus socket the broker listens on a control socket (hil.brokerctl; hil.busctl is its client).
A reader more than `max_backlog_frames` behind loses the records that do not fit, counted per client.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import errno
import logging
import os
import selectors
import signal
import socket
import sys
import time
from pathlib import Path

from hil import argtypes, canerror, localwire
from hil.brokerctl import ControlServer
from hil.localwire import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CTRL_ID,
    F_CONFIRM,
    F_DROPPED,
    FRAME,
    FRAME_SIZE,
    JOIN_OWN,
    OP_JOIN,
    RECORD_SIZE,
    TAIL,
)
from hil.proc import lifeline_closed

log = logging.getLogger("hil.localbus")

DEFAULT_MAX_BACKLOG_FRAMES = 65536
# Frames a node queues behind its controller's transmit buffer. SocketCAN's CAN devices default to txqueuelen 10;
# HIL benches raise it. 32 holds a controller's cycle with a full XCP DAQ burst behind it (4 + 13 frames).
DEFAULT_TX_QUEUE_FRAMES = 32
DEFAULT_RESTART_MS = 100     # as `ip link set canX type can restart-ms 100`; 0: only a restart on request
_READ_SIZE = 64 * FRAME_SIZE
_CTRL = CTRL_ID.to_bytes(4, "little")
_IDLE_S = 0.2
PR_SET_TIMERSLACK = 29


def reachable(path: Path) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True


def listen_unix(path: Path) -> socket.socket:
    """A listening Unix socket at `path`, mode 0600 in a 0700 directory; a stale file is replaced."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if reachable(path):
        raise OSError(errno.EADDRINUSE, f"a local bus broker already answers at {path}")
    path.unlink(missing_ok=True)   # a stale socket file from a broker that died
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old = os.umask(0o177)
    try:
        sock.bind(str(path))
    finally:
        os.umask(old)
    sock.listen(16)
    sock.setblocking(False)
    return sock


class _Client:
    __slots__ = ("confirms", "dropped", "enobufs", "frames_in", "joined", "name", "node", "out", "pending",
                 "queued", "sock")

    def __init__(self, sock: socket.socket, name: str):
        self.sock = sock
        self.name = name
        self.pending = b""      # a partial record read from this client
        self.out = bytearray()  # records waiting for this client's socket to drain
        self.dropped = 0        # records lost for it (backlog full)
        self.frames_in = 0
        self.joined = False     # receives the bus (a JOIN was answered)
        self.confirms = False   # its own frames come back confirmed
        self.node: int | None = None   # its node in the timed bus
        self.queued = 0         # timed: frames submitted, neither confirmed nor dropped yet
        self.enobufs = 0        # timed: frames the model refused (transmit queue full)


def frame_record(can_id: int, dlc: int, data: bytes, wire_ns: int, flags: int = 0) -> bytes:
    return FRAME.pack(can_id, dlc, data) + TAIL.pack(wire_ns, flags)


class Broker:
    """The relay or the timed bus, and its sockets (module docstring)."""

    def __init__(self, channel: str, *, max_backlog_frames: int = DEFAULT_MAX_BACKLOG_FRAMES, bitrate_bps: int = 0,
                 tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES, restart_ms: int = DEFAULT_RESTART_MS, seed: int = 0):
        if not 0 <= bitrate_bps <= localwire.MAX_BITRATE_BPS:
            raise ValueError(f"bitrate {bitrate_bps} not in [0, {localwire.MAX_BITRATE_BPS}] bit/s")
        if not 0 <= tx_queue_frames <= 65534:
            raise ValueError(f"tx_queue_frames {tx_queue_frames} not in [0, 65534]")
        self.path = localwire.socket_path(channel)
        self.control_path = localwire.control_path(channel)
        self.bitrate_bps = bitrate_bps
        self.tx_queue_frames = tx_queue_frames
        self.restart_ms = restart_ms
        self.max_backlog = max_backlog_frames * RECORD_SIZE
        self.frames_relayed = 0
        self.dropped = 0
        self.invalid = 0
        self.started_ns = time.monotonic_ns()
        self.bus = None
        if bitrate_bps:
            from hil.core.canbus import TimedBus  # why: the model only for a timed bus; every client imports us

            self.bus = TimedBus(bitrate_bps, tx_queue_frames=tx_queue_frames, restart_ns=restart_ms * 1_000_000,
                                seed=seed)
        self.node_names: dict[int, str] = {}      # timed: model node -> name (babblers too)
        self.node_levels: dict[int, str] = {}     # timed: each node's last level (canerror.LEVELS)
        self._clients: dict[int, _Client] = {}
        self._by_node: dict[int, _Client] = {}
        # select(), not epoll, on a timed bus: epoll's timeout has millisecond resolution, the wire needs tens
        # of microseconds.
        self._sel = selectors.SelectSelector() if self.bus is not None else selectors.DefaultSelector()
        self._running = True   # from the start: a stop() that comes before serve_forever() must hold
        self.idle_collector = None   # hil.timing.IdleCollector when run() froze the garbage collector
        self._next_name = 0
        self._lifeline: int | None = None
        self._greeting = localwire.greeting(bitrate_bps, tx_queue_frames)
        self._listener = listen_unix(self.path)
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        try:
            self.control = ControlServer(self, listen_unix(self.control_path))
        except BaseException:
            self._listener.close()
            self.path.unlink(missing_ok=True)
            raise
        self._sel.register(self.control.listener, selectors.EVENT_READ, self.control)

    # ------------------------------------------------------------------------------------------ clients
    @property
    def clients(self) -> list[_Client]:
        return list(self._clients.values())

    def _accept(self) -> None:
        sock, _ = self._listener.accept()
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            # Records are twice a can_frame's size: twice the buffer holds as many frames for a reader behind
            # (the kernel doubles what is set; wmem_max caps it).
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF,
                            sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) * RECORD_SIZE // FRAME_SIZE // 2)
        try:
            sock.send(self._greeting)   # a fresh socket's buffer always has room for 16 bytes
        except OSError:
            sock.close()
            return
        self._next_name += 1
        client = _Client(sock, f"client{self._next_name}")
        self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, client)
        log.debug("%s connected (%d clients)", client.name, len(self._clients))

    def unique_name(self, name: str) -> str:
        taken = {c.name for c in self._clients.values() if c.joined} | set(self.node_names.values())
        if name not in taken:
            return name
        k = 2
        while f"{name}-{k}" in taken:
            k += 1
        return f"{name}-{k}"

    def _join(self, client: _Client, raw: bytes, flags: int) -> None:
        try:
            name = localwire.check_node_name(raw.decode())
        except (UnicodeDecodeError, ValueError):
            name = client.name
        client.name = self.unique_name(name)
        self._add_node(client)
        if client.node is not None:   # a sender that joins after its first frames keeps its node
            self.node_names[client.node] = client.name
        client.joined = True
        client.confirms = self.bus is not None or bool(flags & JOIN_OWN)
        self._deliver(client, localwire.joined_record(client.node if client.node is not None else 0, client.name))
        log.info("%s joined (%d clients)", client.name, len(self._clients))

    def _add_node(self, client: _Client) -> None:
        if self.bus is not None and client.node is None:
            client.node = self.bus.add_node(client.name)
            self.node_names[client.node] = client.name
            self._by_node[client.node] = client

    def _drop(self, client: _Client) -> None:
        self._sel.unregister(client.sock)
        del self._clients[client.sock.fileno()]
        client.sock.close()
        if client.node is not None:
            self.bus.remove_node(client.node)
            self._by_node.pop(client.node, None)
            self.node_names.pop(client.node, None)
            self.node_levels.pop(client.node, None)
        log.info("%s left after %d frames in, %d dropped for it", client.name, client.frames_in, client.dropped)

    # -------------------------------------------------------------------------------------- reading
    def _read(self, client: _Client) -> None:
        try:
            chunk = client.sock.recv(_READ_SIZE)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:
            self._drop(client)
            return
        data = client.pending + chunk if client.pending else chunk
        whole = len(data) - len(data) % FRAME_SIZE
        client.pending = data[whole:]
        if not whole:
            return
        if data.find(_CTRL, 0, whole) >= 0:
            frames = self._control_records(client, data, whole)
        else:
            frames = data[:whole] if client.pending else data
        if frames and client.sock.fileno() in self._clients:
            n = len(frames) // FRAME_SIZE
            client.frames_in += n
            self.frames_relayed += n
            if self.bus is None:
                self._relay(client, frames)
            else:
                self._submit(client, frames)

    def _control_records(self, client: _Client, data: bytes, whole: int) -> bytes:
        """The frames among `data`'s whole records, with the JOINs among them acted on (a JOIN whose name has
        not all come waits in `client.pending`)."""
        frames, i = [], 0
        while i < whole:
            record = data[i:i + FRAME_SIZE]
            if record[:4] != _CTRL:
                frames.append(record)
                i += FRAME_SIZE
                continue
            if record[4] != OP_JOIN or client.joined:
                self.invalid += 1
                i += FRAME_SIZE
                continue
            n = record[8]
            end = i + FRAME_SIZE + len(localwire.padded(bytes(n), FRAME_SIZE))
            if end > len(data):
                break
            self._join(client, data[i + FRAME_SIZE:i + FRAME_SIZE + n], record[9])
            i = end
        client.pending = data[i:]
        return b"".join(frames)

    def _relay(self, client: _Client, frames: bytes) -> None:
        """Instant bus: every frame to every other joined client at once (and back to a sender that asked)."""
        now = time.monotonic_ns()
        tail = TAIL.pack(now, 0)
        records = b"".join(frames[j:j + FRAME_SIZE] + tail for j in range(0, len(frames), FRAME_SIZE))
        for other in list(self._clients.values()):
            if other is not client and other.joined:
                self._deliver(other, records)
        if client.confirms:
            confirm = TAIL.pack(now, F_CONFIRM)
            self._deliver(client, b"".join(frames[j:j + FRAME_SIZE] + confirm
                                           for j in range(0, len(frames), FRAME_SIZE)))

    def _submit(self, client: _Client, frames: bytes) -> None:
        """Timed bus: each frame into the client's node's transmit FIFO; a refused one comes back F_DROPPED."""
        from hil.core.canframe import Frame  # why: as TimedBus (imported by the first timed bus, cached after)

        self._add_node(client)
        now = time.monotonic_ns()
        refused = []
        for j in range(0, len(frames), FRAME_SIZE):
            can_id, dlc, data = FRAME.unpack_from(frames, j)
            frame = None
            if dlc <= 8 and not can_id & CAN_ERR_FLAG and can_id != CTRL_ID:
                remote, extended = bool(can_id & CAN_RTR_FLAG), bool(can_id & CAN_EFF_FLAG)
                try:
                    frame = Frame(can_id & CAN_EFF_MASK, extended=extended, remote=remote, dlc=dlc,
                                  data=b"" if remote else data[:dlc])
                except ValueError:
                    frame = None
            if frame is None:
                self.invalid += 1
            elif self.bus.submit(client.node, frame, now):
                client.queued += 1
                continue
            elif self.bus.node(client.node).state.value != "bus_off":
                client.enobufs += 1   # a client that counts its frames in flight never gets here
            # Refused (or bus-off: SocketCAN drops a bus-off node's frames without a word): back F_DROPPED.
            refused.append(frame_record(can_id, min(dlc, 8), data, now, F_DROPPED))
        if refused and client.joined:
            self._deliver(client, b"".join(refused))

    # ------------------------------------------------------------------------------------ the wire
    def _advance(self) -> int:
        """Timed bus: what the model did up to now, to the nodes concerned; returns that now."""
        now = time.monotonic_ns()
        events = self.bus.advance(now)
        if not events:
            return now
        self.control.record(events, now)
        out: dict[_Client, list[bytes]] = {}
        flushed = []
        for ev in events:
            client = self._by_node.get(ev.node)
            if client is None:   # a babbler, or a node that has left
                continue
            if ev.kind == "state":
                self.node_levels[ev.node] = ev.error
                if ev.error == "bus_off":
                    flushed.append(client)
            record = self._record_of(ev, client)
            if record is not None and client.joined:
                out.setdefault(client, []).append(record)
        for client in flushed:
            self._flushed(client, out)
        for client, records in out.items():
            if client.sock.fileno() in self._clients:
                self._deliver(client, b"".join(records))
        return now

    @staticmethod
    def _record_of(ev, client: _Client) -> bytes | None:
        kind = ev.kind
        if kind == "rx" or kind == "tx_done":
            f = ev.frame
            can_id = f.can_id | (CAN_EFF_FLAG if f.extended else 0) | (CAN_RTR_FLAG if f.remote else 0)
            if kind == "rx":
                return frame_record(can_id, f.dlc, f.data, ev.t_ns)
            client.queued = max(client.queued - 1, 0)
            return frame_record(can_id, f.dlc, f.data, ev.t_ns, F_CONFIRM)
        if kind == "error":
            err = canerror.protocol_error(ev.error, transmitter=ev.error == "bit" or ev.sender == ev.node,
                                          tec=ev.tec, rec=ev.rec)
        elif kind == "state":
            err = canerror.state_change(ev.error, tec=ev.tec, rec=ev.rec)
        else:
            return None
        return frame_record(err.can_id, canerror.CAN_ERR_DLC, err.data, ev.t_ns)

    def _flushed(self, client: _Client, out: dict) -> None:
        """A node gone bus-off lost its transmit FIFO: those frames come back to their sender F_DROPPED (after
        the error frames that say why), so its count of frames in flight stays the model's."""
        lost = client.queued - self.bus.node(client.node).queued
        if lost > 0:
            client.queued -= lost
            if client.joined:
                out.setdefault(client, []).append(
                    frame_record(CTRL_ID, 0, bytes(8), time.monotonic_ns(), F_DROPPED) * lost)

    # ----------------------------------------------------------------------------------- writing
    def _deliver(self, client: _Client, records: bytes) -> None:
        if not client.out:
            try:
                sent = client.sock.send(records)
            except BlockingIOError:
                sent = 0
            except OSError:
                self._drop(client)
                return
            records = records[sent:]
            if not records:
                return
            # A record split by a short write must be finished before anything else goes out.
        room = self.max_backlog - len(client.out)
        if len(records) > room:
            keep = max(room - room % RECORD_SIZE, 0) + len(records) % RECORD_SIZE
            lost = (len(records) - keep) // RECORD_SIZE
            client.dropped += lost
            self.dropped += lost
            records = records[:keep] if keep else b""
        if records:
            was_empty = not client.out
            client.out += records
            if was_empty:
                self._sel.modify(client.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, client)

    def _write(self, client: _Client) -> None:
        try:
            sent = client.sock.send(client.out)
        except BlockingIOError:
            return
        except OSError:
            self._drop(client)
            return
        del client.out[:sent]
        if not client.out:
            self._sel.modify(client.sock, selectors.EVENT_READ, client)

    # -------------------------------------------------------------------------------------- the loop
    def watch_lifeline(self, fd: int) -> None:
        """Stop when `fd` (the starter's pipe) reaches end of file: the process that started us is gone.
        The lifeline of hil.proc, watched in this loop's selector rather than by a thread of its own."""
        os.set_blocking(fd, False)
        self._lifeline = fd
        self._sel.register(fd, selectors.EVENT_READ, "lifeline")

    def _check_lifeline(self) -> None:
        if lifeline_closed(self._lifeline):
            log.info("the starting process is gone; stopping")
            self.stop()

    def _timeout(self) -> float:
        if self.bus is None:
            return _IDLE_S
        t = self.bus.next_event_ns()
        if t is None:
            return _IDLE_S
        return min(max(t - time.monotonic_ns(), 0) / 1e9, _IDLE_S)

    def serve_forever(self, ready=None) -> None:
        if ready is not None:
            ready()
        control, collector = self.control, self.idle_collector
        timeout = self._timeout()
        try:
            while self._running:
                for key, events in self._sel.select(timeout):
                    client = key.data
                    if client is None:
                        self._accept()
                    elif client == "lifeline":
                        self._check_lifeline()
                    elif client is control:
                        control.accept(self._sel)
                    elif type(client) is not _Client:
                        control.serve(client, events, self._sel)
                    else:
                        if events & selectors.EVENT_WRITE and client.sock.fileno() in self._clients:
                            self._write(client)
                        if events & selectors.EVENT_READ and client.sock.fileno() in self._clients:
                            self._read(client)
                if self.bus is not None:
                    # The model's time, not the clock's: a babbler must not leave the model (and its name the
                    # trace) before the model has delivered its last frame, however long the loop was held.
                    control.tick(self._advance())
                timeout = self._timeout()
                if collector is not None:
                    done = collector.collections
                    collector.maybe(int(timeout * 1e9))
                    if collector.collections != done:   # it took some of the slack
                        timeout = self._timeout()
        finally:
            self.close()

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        for client in list(self._clients.values()):
            self._drop(client)
        if self._lifeline is not None:
            self._sel.unregister(self._lifeline)
            self._lifeline = None
        self.control.close(self._sel)
        self._sel.unregister(self._listener)
        self._listener.close()
        self._sel.close()
        self.path.unlink(missing_ok=True)
        self.control_path.unlink(missing_ok=True)


def add_arguments(parser: argparse.ArgumentParser, *, bitrate_default: int = 0) -> None:
    parser.add_argument("--channel", default="vcan0", type=argtypes.channel_name,
                        help="local bus: name (socket in $XDG_RUNTIME_DIR/hil or /tmp/hil-UID) or a socket path "
                             "(default vcan0)")
    parser.add_argument("--max-backlog", type=argtypes.count, default=DEFAULT_MAX_BACKLOG_FRAMES, metavar="FRAMES",
                        help=f"local bus: frames held for a slow reader before its frames drop "
                             f"(default {DEFAULT_MAX_BACKLOG_FRAMES})")
    parser.add_argument("--bitrate", type=argtypes.bitrate, default=bitrate_default, metavar="BPS",
                        help=f"local bus: bit rate in bit/s, {argtypes.bitrate.span}; 0 relays every frame at once "
                             f"(no wire time, arbitration or errors), above 0 a bit-timed classic CAN bus "
                             f"(default {bitrate_default}). A kernel vcan0/can0 has its own (ip link), not this")
    parser.add_argument("--tx-queue", type=argtypes.number(int, lo=0, hi=65534), default=DEFAULT_TX_QUEUE_FRAMES,
                        metavar="FRAMES", help="timed local bus: frames each node queues behind the one in its "
                        "controller (SocketCAN's txqueuelen, 10 on a real interface); a send beyond fails with "
                        f"ENOBUFS (default {DEFAULT_TX_QUEUE_FRAMES}: a controller's cycle with a full XCP DAQ burst)")
    parser.add_argument("--restart-ms", type=argtypes.number(int, lo=0, hi=60_000), default=DEFAULT_RESTART_MS,
                        metavar="MS", help="timed local bus: a bus-off node restarts by itself after this long, as "
                        f"SocketCAN's restart-ms; 0 only on request (default {DEFAULT_RESTART_MS})")
    parser.add_argument("--seed", type=argtypes.number(int, lo=0, hi=2**32 - 1), default=0, metavar="S",
                        help="timed local bus: seed of the injected faults' randomness (default 0)")
    parser.add_argument("--stdin-lifeline", action="store_true",
                        help="exit when standard input closes (set by a process that starts the broker for itself)")


def _fine_timer_slack() -> None:
    """A timed bus wakes for each frame's end: 1 ns timer slack instead of the default 50 us (SCHED_FIFO has
    none anyway)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    from hil.timing import BUS_FIFO_PRIORITY, IdleCollector, realtime_setup  # why: numpy; bus clients import us

    # The broker relays every frame of the loop: at the services' SCHED_FIFO priority where permitted (set up
    # before the socket exists: a broker that answers must also be ready to stop cleanly). Its collector is
    # frozen as the services' are (a collection of the start-up's objects paused it 2-5 ms, 30-55 ms in its first
    # seconds) and runs where the wire leaves the loop slack.
    setup = realtime_setup(fifo_priority=BUS_FIFO_PRIORITY)
    for notice in setup.notices:
        log.warning("%s", notice)
    # The handlers come before the socket: a SIGTERM right after it answers must still clean it up.
    stopping: list = []
    brokers: list[Broker] = []

    def on_signal(*_):
        stopping.append(True)
        for b in brokers:
            b.stop()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    bitrate = getattr(args, "bitrate", 0) or 0
    try:
        broker = Broker(args.channel, max_backlog_frames=args.max_backlog, bitrate_bps=bitrate,
                        tx_queue_frames=getattr(args, "tx_queue", DEFAULT_TX_QUEUE_FRAMES),
                        restart_ms=getattr(args, "restart_ms", DEFAULT_RESTART_MS), seed=getattr(args, "seed", 0))
    except ValueError as exc:
        print(f"hil bus up: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"hil bus up: {exc.strerror or exc}", file=sys.stderr)
        return 1
    if setup.gc_frozen:
        # Never the oldest generation: the wire's slack does not say when a client sends next, and a full pass
        # held the broker 6-9 ms (a late cycle of the loop once a minute).
        broker.idle_collector = IdleCollector(min_slack_ns=2_000_000, oldest=1)
    brokers.append(broker)
    if stopping:
        broker.stop()
    if bitrate:
        _fine_timer_slack()
    if getattr(args, "stdin_lifeline", False):
        broker.watch_lifeline(sys.stdin.fileno())
    log.info("local CAN bus at %s (%s)", broker.path, f"{bitrate} bit/s" if bitrate else "instant")
    broker.serve_forever()
    log.info("relayed %d frames, dropped %d", broker.frames_relayed, broker.dropped)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.localbus", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
