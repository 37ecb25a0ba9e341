"""The local bus: SocketCAN frame records over a Unix-domain socket, relayed by one broker process.

The fast path for lockstep runs on one machine without kernel CAN. python-can-remote (the `hub` backend)
costs two websocket hops per frame and a thread hand-off per client in its server, which is more than the
loop itself in lockstep. Here a frame is one `struct can_frame` record, as SocketCAN's raw sockets carry it;
a client's send is one `send()` call and a receive drains every record the socket holds (hil.localwire has
the protocol).

Bus semantics follow a CAN bus: every frame reaches every other node and is not echoed to its sender (unless
`receive_own_messages`). The broker either relays each frame at once in the order it read them (bit rate
0), or runs a bit-timed classic CAN bus (hil.core.canbus): each client is a node with a transmit queue of
`tx_queue_frames`, frames win arbitration lowest ID first, take their wire time, and arrive stamped with the
broker's time of their end of frame; error frames tell each node of bus errors and of its own fault
confinement state. A reader that falls more than `max_backlog_frames` behind loses the frames that do not fit,
counted per client, as a SocketCAN receive queue drops on overflow.

This client, like a SocketCAN socket: `send` raises `can.CanOperationError` with `error_code` ENOBUFS when its
node's transmit queue is full (counted in `enobufs`; the frames in flight are those the broker has not yet
confirmed); error frames are delivered as `is_error_frame` messages unless `ignore_rx_error_frames`, and kept
track of in `error_state`, `tec` and `rec`.

The socket is a file (mode 0600 in a 0700 directory), so nothing listens on any network interface. A bare
channel name maps to `$XDG_RUNTIME_DIR/hil/can-<name>.sock` (or `/tmp/hil-<uid>/`); a channel containing a
slash is the socket path itself. Clients are python-can buses, also as `can.Bus(interface="hil_local")`.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import os
import select
import socket
import sys
import threading
import time

import can

from hil import canerror, localbroker, localwire
from hil.localbroker import DEFAULT_MAX_BACKLOG_FRAMES, Broker, add_arguments, run  # noqa: F401 (the broker's CLI)
from hil.localwire import (  # noqa: F401 (the protocol, as this module always offered it)
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    F_CONFIRM,
    F_DROPPED,
    F_JOINED,
    FRAME,
    FRAME_SIZE,
    GREETING,
    HELLO,
    MAGIC,
    RECORD,
    RECORD_SIZE,
    VERSION,
    pack,
    socket_dir,
    socket_path,
)

log = logging.getLogger("hil.localbus")

_READ_SIZE = 64 * RECORD_SIZE
DEFAULT_RECONNECT_S = 10.0   # how long a client waits for a restarted broker before a receive raises
RECONNECT_POLL_S = 0.005
MAX_PENDING_FRAMES = DEFAULT_MAX_BACKLOG_FRAMES   # received frames held for a receive that has not come


class LocalMessage(can.Message):
    """A received frame with the broker's time of its end on the wire, exactly (CLOCK_MONOTONIC ns)."""

    __slots__ = ("wire_ns",)


def default_node_name() -> str:
    """The program's name (a package's, for `python -m PKG`), as a node name."""
    argv0 = sys.argv[0] if sys.argv else ""
    base = os.path.basename(argv0)
    if base == "__main__.py":
        base = os.path.basename(os.path.dirname(argv0))
    name = "".join(c for c in base.removesuffix(".py") if c.isalnum() or c in "_.")[: localwire.MAX_NAME]
    return name or "client"


def broker_reachable(channel: str) -> bool:
    try:
        path = socket_path(channel)
    except ValueError:
        return False
    return localbroker.reachable(path)


class TxQueueFull(can.CanOperationError):
    """ENOBUFS: the node's transmit queue is full; `refused` frames of the send were not sent."""

    def __init__(self, message: str, refused: int):
        super().__init__(message, errno.ENOBUFS)
        self.refused = refused


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    out = b""
    while len(out) < n:
        chunk = sock.recv(n - len(out))
        if not chunk:
            break
        out += chunk
    return out


class LocalBus(can.BusABC):
    """A python-can bus on the local broker's socket: one node of its bus."""

    def __init__(self, channel: str = "vcan0", receive_spin_s: float = 0.0, *,
                 reconnect_s: float = DEFAULT_RECONNECT_S, node_name: str | None = None,
                 bus_bitrate: int | None = None, receive_own_messages: bool = False,
                 ignore_rx_error_frames: bool = False, **kwargs):
        """`receive_spin_s`: poll this long before blocking in a receive. In lockstep the peers answer within a
        fraction of a millisecond, and on a VM a process that blocks lets its virtual CPU halt, which costs
        more per wake-up than the answer takes; polling keeps it awake. Costs a core while it waits.

        `reconnect_s`: when the broker goes away (restarted, killed), keep trying to reconnect every
        `RECONNECT_POLL_S` for this long before a receive raises. Meanwhile receives return nothing and sends are
        dropped, counted in `frames_dropped_offline`, as a CAN controller off the bus loses them. 0 raises at
        once. The first connection must succeed here, at once.

        `node_name`: the node's name on the bus (default: the program's); the broker makes it unique.
        `bus_bitrate`: the bit rate this bus must have (bit/s, 0 for an instant bus); a broker that runs another
        refuses the connection. None joins whatever the broker runs. python-can's own `bitrate` (which tools such
        as pyxcp always pass) is the broker's business here, as an interface's is on SocketCAN: ignored."""
        if not 0.0 <= receive_spin_s <= 0.1:
            raise ValueError(f"receive_spin_s {receive_spin_s} not in [0, 0.1] s")
        if not 0.0 <= reconnect_s <= 86_400:
            raise ValueError(f"reconnect_s {reconnect_s} not in [0, 86400] s")
        if bus_bitrate is not None and not 0 <= int(bus_bitrate) <= localwire.MAX_BITRATE_BPS:
            raise ValueError(f"bus_bitrate {bus_bitrate} not in [0, {localwire.MAX_BITRATE_BPS}] bit/s")
        self.channel = channel
        self._spin_s = float(receive_spin_s)
        self._path = socket_path(channel)
        self._reconnect_s = float(reconnect_s)
        self._want_bitrate = None if bus_bitrate is None else int(bus_bitrate)
        self._want_name = localwire.check_node_name(node_name or default_node_name())
        self.receive_own_messages = bool(receive_own_messages)
        self.ignore_rx_error_frames = bool(ignore_rx_error_frames)
        self._down_since: float | None = None
        self._next_try = 0.0
        self._last_error = ""
        self.reconnects = 0
        self.frames_dropped_offline = 0
        self.invalid_records = 0
        self.enobufs = 0               # frames refused because the transmit queue was full (ENOBUFS)
        self.tx_dropped = 0            # frames the broker confirmed as never sent (F_DROPPED)
        self.error_frames = 0          # error frames received
        self.rx_overflow = 0           # received frames lost because nobody received for MAX_PENDING_FRAMES
        self._tracked = 0              # frames written that the broker will confirm ...
        self._settled = 0              # ... and those it has confirmed or dropped (in flight: the difference)
        self._status = canerror.NodeErrorState()
        self._buf = bytearray()
        self._rxq: collections.deque[can.Message] = collections.deque()
        self._rx_lock = threading.Lock()
        self._sock: socket.socket | None = None
        try:
            self._sock = self._connect()
        except OSError as exc:
            raise can.CanInitializationError(
                f"no local bus broker at {self._path} ({exc.strerror or exc}); start one with "
                f"`hil bus up --bus local --channel {channel}`") from exc
        self.channel_info = f"hil local bus {self._path}"
        super().__init__(channel, **kwargs)

    # ------------------------------------------------------------------------------------- connection
    def _connect(self, hello_timeout_s: float = 5.0) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.connect(str(self._path))
            sock.settimeout(hello_timeout_s)
            self._handshake(sock)
        except BaseException:
            sock.close()
            raise
        sock.setblocking(False)
        self._tracked = self._settled = 0
        self._status = canerror.NodeErrorState()
        self._epoch_offset_ns = time.time_ns() - time.monotonic_ns()
        return sock

    def _handshake(self, sock: socket.socket) -> None:
        try:
            hello = _recv_exact(sock, GREETING.size)
        except OSError as exc:
            raise can.CanInitializationError(f"the local bus broker at {self._path} did not greet: {exc}") from exc
        if hello.startswith(b"hil-localbus/"):
            raise can.CanInitializationError(f"{self._path} is an older local bus broker ({hello.rstrip(bytes(1))!r}); "
                                             f"this client speaks protocol {VERSION}: restart the broker")
        if len(hello) < GREETING.size or hello[:8] != MAGIC:
            raise can.CanInitializationError(f"{self._path} is not a local bus broker (greeting {hello!r})")
        _, version, tx_queue, bitrate = GREETING.unpack(hello)
        if version != VERSION:
            raise can.CanInitializationError(f"the local bus broker at {self._path} speaks protocol {version}, this "
                                             f"client {VERSION}: restart the broker")
        if self._want_bitrate is not None and bitrate != self._want_bitrate:
            raise can.CanInitializationError(
                f"the local bus at {self._path} runs at {bitrate} bit/s, not {self._want_bitrate} bit/s as asked "
                f"(--bitrate): join it with --bitrate {bitrate}, or give this one a bus of its own (--channel)")
        self.bitrate, self.tx_queue_frames = bitrate, tx_queue
        sock.sendall(localwire.join_record(self._want_name, own=self.receive_own_messages))
        try:
            head = _recv_exact(sock, RECORD_SIZE)
            if len(head) < RECORD_SIZE or RECORD.unpack(head)[4] != F_JOINED:
                raise can.CanInitializationError(f"the local bus broker at {self._path} did not let {self._want_name!r}"
                                                 f" join (answer {head[:RECORD_SIZE]!r})")
            index, n = int.from_bytes(head[8:10], "little"), head[10]   # in the record's data field
            self.node_name = _recv_exact(sock, len(localwire.padded(bytes(n), RECORD_SIZE)))[:n].decode()
            self.node_index = index
        except OSError as exc:
            raise can.CanInitializationError(f"the local bus broker at {self._path} did not answer the join: "
                                             f"{exc}") from exc

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def inflight(self) -> int:
        """Frames sent that have not yet left the bus (nor been dropped), as far as the broker has said."""
        return self._tracked - self._settled

    @property
    def error_state(self) -> canerror.ErrorState:
        return self._status.state

    @property
    def tec(self) -> int:
        return self._status.tec

    @property
    def rec(self) -> int:
        return self._status.rec

    def _lost(self, why: str) -> None:
        """The broker went away: raise at once (reconnect_s 0), or close and reconnect later."""
        if self._reconnect_s <= 0:
            raise can.CanOperationError(why)
        with contextlib.suppress(OSError):
            self._sock.close()
        self._sock = None
        self._buf.clear()
        self._down_since = time.monotonic()
        self._next_try = 0.0
        log.warning("%s; reconnecting for up to %g s", why, self._reconnect_s)

    def _ensure(self) -> bool:
        """Connected, or reconnected now (tried at most every RECONNECT_POLL_S); raises once the broker has been
        gone for longer than reconnect_s."""
        if self._sock is not None:
            return True
        now = time.monotonic()
        if now - self._down_since > self._reconnect_s:
            raise can.CanOperationError(f"the local bus broker at {self._path} has been gone for "
                                        f"{now - self._down_since:.0f} s{self._last_error}")
        if now < self._next_try:
            return False
        self._next_try = now + RECONNECT_POLL_S
        try:
            sock = self._connect(hello_timeout_s=0.5)
        except can.CanInitializationError as exc:
            self._last_error = f" (last try: {exc})"
            return False
        except OSError:
            return False
        self._sock = sock
        self.reconnects += 1
        log.warning("reconnected to the local bus broker at %s after %.3f s", self._path, now - self._down_since)
        self._down_since = None
        return True

    def _wait_reconnect(self, timeout: float | None) -> bool:
        end = None if timeout is None else time.monotonic() + timeout
        while not self._ensure():
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return False
            time.sleep(RECONNECT_POLL_S if left is None else min(RECONNECT_POLL_S, left))
        return True

    def fileno(self) -> int:
        return self._sock.fileno() if self._sock is not None else -1

    # ---------------------------------------------------------------------------------------- receive
    def _fill(self, timeout: float | None) -> None:
        if self._spin_s and (timeout is None or timeout > 0):
            window = self._spin_s if timeout is None else min(self._spin_s, timeout)
            end = time.perf_counter() + window
            while True:
                if self._read_some() or self._sock is None:
                    return
                if time.perf_counter() >= end:
                    break
                os.sched_yield()  # lets the broker run on this core when it is the one to wake
            if timeout is not None:
                timeout = max(timeout - window, 0.0)
        if self._sock is not None and self._wait(select.POLLIN, timeout):
            self._read_some()

    def _read_some(self) -> bool:
        """Take in what the socket holds (frames to the queue, confirmations counted); False when it held
        nothing."""
        with self._rx_lock:
            sock = self._sock
            if sock is None:
                return False
            try:
                chunk = sock.recv(_READ_SIZE)
            except BlockingIOError:
                return False
            except OSError as exc:
                self._lost(f"local bus {self._path}: {exc.strerror}")
                return False
            if not chunk:
                self._lost(f"the local bus broker at {self._path} closed the connection")
                return False
            buf = self._buf
            buf += chunk
            whole = len(buf) - len(buf) % RECORD_SIZE
            if whole:
                self._take(buf, whole)
                del buf[:whole]
            return True

    def _take(self, buf: bytearray, whole: int) -> None:
        rxq, channel, offset_ns = self._rxq, self.channel, self._epoch_offset_ns
        for off in range(0, whole, RECORD_SIZE):
            can_id, dlc, data, wire_ns, flags = RECORD.unpack_from(buf, off)
            if dlc > 8:
                self.invalid_records += 1
                continue
            remote = bool(can_id & CAN_RTR_FLAG)
            own = bool(flags & (F_CONFIRM | F_DROPPED))
            if own:
                self._settled += 1
                if flags & F_DROPPED:
                    self.tx_dropped += 1
                    continue
                if not self.receive_own_messages:
                    continue
            elif can_id & CAN_ERR_FLAG:
                self.error_frames += 1
                self._status = canerror.apply(self._status, can_id & CAN_EFF_MASK, data)
                if self.ignore_rx_error_frames:
                    continue
            if len(rxq) >= MAX_PENDING_FRAMES:
                self.rx_overflow += 1
                continue
            msg = LocalMessage(timestamp=(wire_ns + offset_ns) / 1e9, arbitration_id=can_id & CAN_EFF_MASK,
                               is_extended_id=bool(can_id & CAN_EFF_FLAG), is_remote_frame=remote,
                               is_error_frame=bool(can_id & CAN_ERR_FLAG), dlc=dlc,
                               data=None if remote else data[:dlc], channel=channel, is_rx=not own)
            msg.wire_ns = wire_ns
            rxq.append(msg)

    def _wait(self, event: int, timeout: float | None) -> bool:
        # select(), not epoll or poll: those round a timeout up to whole milliseconds, and python-can's recv()
        # loop waits again for the remainder, so a 9 ms receive took 10-11 ms and a real-time plant was late.
        sock, reading = (self._sock,), event == select.POLLIN
        try:
            r, w, _ = select.select(sock if reading else (), () if reading else sock, (), timeout)
            return bool(r or w)
        except ValueError:   # a descriptor beyond FD_SETSIZE: poll, at millisecond resolution
            poller = select.poll()
            poller.register(self._sock, event)
            return bool(poller.poll(None if timeout is None else max(timeout, 0.0) * 1e3))

    def _recv_internal(self, timeout: float | None):
        if self._rxq:
            return self._rxq.popleft(), False
        if self._sock is None:
            self._wait_reconnect(timeout)
            return None, False   # python-can's recv() calls again for what is left of its timeout
        self._fill(timeout)
        # The first select may return a partial record; wait a little for the rest.
        while not self._rxq and self._buf and self._sock is not None:
            self._fill(0.01)
        if self._rxq:
            return self._rxq.popleft(), False
        return None, False

    # ------------------------------------------------------------------------------------------- send
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send_records([pack(msg)], timeout)

    def send_burst(self, msgs: list[can.Message], timeout: float | None = None) -> None:
        """Send frames back to back in one write, as a controller queues a cycle's frames in its TX mailboxes;
        the broker relays them together, so the receiver wakes once per burst instead of once per frame. On a
        timed bus the frames that fit the transmit queue go; for the others TxQueueFull (ENOBUFS) says how many."""
        self._send_records([pack(m) for m in msgs], timeout)

    def _room(self, want: int) -> int:
        """How many of `want` frames the transmit queue takes now (all on an instant bus)."""
        if not self.bitrate:
            return want
        limit = self.tx_queue_frames + 1   # the queue and the controller's own transmit buffer
        if self._tracked - self._settled + want > limit:
            self._read_some()   # the confirmations that came since (frames for a receive go to its queue)
        return max(0, min(want, limit - (self._tracked - self._settled)))

    def _send_records(self, records: list[bytes], timeout: float | None) -> None:
        if not self._ensure():
            self.frames_dropped_offline += len(records)
            return
        room = self._room(len(records))
        refused = len(records) - room
        if room:
            if self.bitrate or self.receive_own_messages:
                self._tracked += room
            self._write(b"".join(records[:room]) if room > 1 else records[0], timeout)
        if refused:
            self.enobufs += refused
            raise TxQueueFull(f"local bus {self.node_name}: transmit queue full ({self.inflight} frames in flight), "
                              f"{refused} of {len(records)} frame(s) not sent", refused)

    def _write(self, record: bytes, timeout: float | None) -> None:
        deadline = None if timeout is None else time.monotonic() + timeout
        view = memoryview(record)
        while view:
            try:
                sent = self._sock.send(view)
            except BlockingIOError:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise can.CanOperationError("local bus send timed out (the broker is not reading)") from None
                self._wait(select.POLLOUT, left)
                continue
            except OSError as exc:
                self._lost(f"local bus {self._path}: {exc.strerror}")
                self.frames_dropped_offline += (len(view) + FRAME_SIZE - 1) // FRAME_SIZE
                return
            view = view[sent:]

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        if self._sock is not None:
            self._sock.close()


def main(argv: list[str] | None = None) -> int:
    """`python -m hil.localbus`: the broker (hil.localbroker), under the name every process started it by."""
    return localbroker.main(argv)


if __name__ == "__main__":
    sys.exit(main())
