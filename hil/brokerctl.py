"""The local bus broker's control socket: JSON lines in, one JSON line out per request (hil.busctl is the
client; the ops and their arguments are listed there).

It runs in the broker's own loop (hil.localbroker registers the sockets in its selector), so a request sees
the bus between two of its events and a fault starts at the broker's clock when it is read. Every argument
is checked, and every node and message named is looked up, before anything changes: a refused request
changes nothing.
"""

from __future__ import annotations

import bisect
import heapq
import json
import logging
import math
import selectors
import socket
import time
from array import array
from collections import deque

from hil import canerror
from hil.localwire import CAN_EFF_FLAG, CAN_RTR_FLAG

log = logging.getLogger("hil.localbus")

MAX_LINE = 65536
SAMPLE_NS = 10_000_000          # the busy-time samples behind a window's load
MAX_WINDOW_MS = 60_000
_WINDOW_SAMPLES = MAX_WINDOW_MS * 1_000_000 // SAMPLE_NS + 2
MAX_TRACE_FRAMES = 1_000_000    # a trace holds this many frames; later ones are counted, not kept
_LINGER_BITS = 2 * 160          # a finished babbler leaves the model two maximal frames after its end


class Refused(ValueError):
    """A request refused with a message for its sender."""


class _Trace:
    """The frames delivered while a trace runs, in flat arrays: no object per frame for the broker's garbage
    collector to walk."""

    __slots__ = ("data", "dlc", "ids", "last", "lost", "names", "nodes", "times")

    def __init__(self):
        self.times = array("q")    # per frame: t_queued, t_start, t_end, t_relay (ns)
        self.ids = array("L")
        self.dlc = array("B")
        self.data = bytearray()    # 8 bytes a frame
        self.nodes = array("I")    # index into names
        self.names: dict[str, int] = {}
        self.last: tuple[int, int | None] | None = None
        self.lost = 0


class _Conn:
    __slots__ = ("inbuf", "out", "sock")

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.inbuf = b""
        self.out = bytearray()


def _ms(req: dict, key: str, default: float | None, *, lo: float = 0.0, hi: float = 86_400_000.0) -> float | None:
    value = req.get(key, default)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
            or not lo <= value <= hi:
        raise Refused(f"{key} must be a number of milliseconds in [{lo:g}, {hi:g}], not {value!r}")
    return float(value)


def _check_keys(req: dict, allowed: set[str]) -> None:
    unknown = sorted(set(req) - allowed - {"op", "kind"})
    if unknown:
        raise Refused(f"unknown argument(s) {', '.join(unknown)}; this request takes {', '.join(sorted(allowed))}")


class ControlServer:
    """Requests on `listener` about `broker` (a hil.localbroker.Broker)."""

    def __init__(self, broker, listener: socket.socket):
        self.broker = broker
        self.listener = listener
        self._conns: list[_Conn] = []
        self._samples: deque[tuple[int, int, int]] = deque(maxlen=_WINDOW_SAMPLES)
        self._codec = None
        self._trace: _Trace | None = None           # frames delivered since `trace start`
        self._babblers: list[tuple[int, int, str]] = []   # (leave the model at, node, name), a heap
        self._retired: dict[str, dict] = {}               # finished babblers' last rows, by name

    # ----------------------------------------------------------------------------------- sockets
    def accept(self, sel: selectors.BaseSelector) -> None:
        try:
            sock, _ = self.listener.accept()
        except OSError:
            return
        sock.setblocking(False)
        conn = _Conn(sock)
        self._conns.append(conn)
        sel.register(sock, selectors.EVENT_READ, conn)

    def _close_conn(self, conn: _Conn, sel: selectors.BaseSelector) -> None:
        sel.unregister(conn.sock)
        conn.sock.close()
        self._conns.remove(conn)

    def serve(self, conn: _Conn, events: int, sel: selectors.BaseSelector) -> None:
        if events & selectors.EVENT_READ:
            try:
                chunk = conn.sock.recv(MAX_LINE)
            except BlockingIOError:
                chunk = None
            except OSError:
                chunk = b""
            if chunk == b"":
                self._close_conn(conn, sel)
                return
            if chunk:
                conn.inbuf += chunk
                while b"\n" in conn.inbuf:
                    line, _, conn.inbuf = conn.inbuf.partition(b"\n")
                    conn.out += json.dumps(self.handle_line(line)).encode() + b"\n"
                if len(conn.inbuf) > MAX_LINE:
                    conn.out += json.dumps({"ok": False, "error": f"request over {MAX_LINE} bytes"}).encode() + b"\n"
                    conn.inbuf = b""
        if conn.out:
            try:
                sent = conn.sock.send(conn.out)
            except BlockingIOError:
                sent = 0
            except OSError:
                self._close_conn(conn, sel)
                return
            del conn.out[:sent]
        sel.modify(conn.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.out else 0), conn)

    def close(self, sel: selectors.BaseSelector) -> None:
        for conn in list(self._conns):
            self._close_conn(conn, sel)
        sel.unregister(self.listener)
        self.listener.close()

    # ----------------------------------------------------------------------------------- requests
    def handle_line(self, line: bytes) -> dict:
        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return {"ok": False, "error": f"not a JSON request: {exc}"}
        if not isinstance(req, dict) or not isinstance(req.get("op"), str):
            return {"ok": False, "error": 'a request is a JSON object with an "op"'}
        return self.handle(req)

    def handle(self, req: dict) -> dict:
        ops = {"info": self.op_info, "nodes": self.op_nodes, "stats": self.op_stats, "fault": self.op_fault,
               "restart": self.op_restart, "trace": self.op_trace}
        op = ops.get(req["op"])
        if op is None:
            return {"ok": False, "error": f"unknown op {req['op']!r}; choose from {', '.join(ops)}"}
        try:
            return {"ok": True, **op(req)}
        except Refused as exc:
            return {"ok": False, "error": str(exc)}
        except Exception as exc:   # a request must never take the bus down
            log.exception("control request %r failed", req)
            return {"ok": False, "error": f"the broker could not carry out {req['op']!r}: {exc!r}"}

    def _timed(self, what: str):
        bus = self.broker.bus
        if bus is None:
            raise Refused(f"{what}: this local bus is instant (bit rate 0) and has no wire; start it with "
                          "--bitrate N (e.g. 500000)")
        return bus

    def op_info(self, req: dict) -> dict:
        _check_keys(req, set())
        b = self.broker
        return {"bitrate_bps": b.bitrate_bps, "tx_queue_frames": b.tx_queue_frames if b.bus is not None else 0,
                "restart_ms": b.restart_ms, "t_ns": time.monotonic_ns(), "clients": len(b.clients),
                "frames_relayed": b.frames_relayed, "records_dropped": b.dropped, "invalid_records": b.invalid}

    def op_nodes(self, req: dict) -> dict:
        _check_keys(req, set())
        b = self.broker
        out = []
        for c in b.clients:
            row = {"name": c.name, "joined": c.joined, "frames_in": c.frames_in, "records_dropped": c.dropped,
                   "enobufs": c.enobufs, "state": canerror.ErrorState.ACTIVE.value, "tec": 0, "rec": 0, "queued": 0}
            if c.node is not None:
                row.update(self._node_row(c.node))
            out.append(row)
        known = {c.node for c in b.clients}
        for node, name in b.node_names.items():
            if node not in known:   # babblers: nodes of the model with no client
                out.append({"name": name, "joined": False, **self._node_row(node)})
        out += self._retired.values()
        return {"nodes": out}

    def _node_row(self, node: int) -> dict:
        st = self.broker.bus.node(node)
        return {"node": node, "state": level(st), "recovering": st.recovering, "tec": st.tec, "rec": st.rec,
                "queued": st.queued, "tx_frames": st.tx_frames, "rx_frames": st.rx_frames,
                "tx_errors": st.tx_errors, "rx_errors": st.rx_errors, "dropped_bus_off": st.dropped_bus_off,
                "flushed": st.flushed, "bus_offs": st.bus_offs, "restarts": st.restarts, "babbler": st.babbler}

    def _node(self, name) -> int:
        names = {v: k for k, v in self.broker.node_names.items()}
        if not isinstance(name, str) or name not in names:
            known = ", ".join(sorted(names)) or "none"
            raise Refused(f"unknown node {name!r}; the bus's nodes: {known}")
        return names[name]

    def _can_id(self, value) -> int:
        """A message ID: a number, "0x..." or a DBC message name."""
        if isinstance(value, bool):
            raise Refused(f"{value!r} is not a CAN ID")
        if isinstance(value, int):
            can_id = value
        elif isinstance(value, str) and value.strip().lower().startswith("0x"):
            try:
                can_id = int(value, 16)
            except ValueError:
                raise Refused(f"{value!r} is not a CAN ID") from None
        elif isinstance(value, str) and value.strip().isdigit():
            can_id = int(value)
        elif isinstance(value, str):
            if self._codec is None:
                from hil.contract import load_codec  # why: cantools (~0.3 s) only when a request names a message

                self._codec = load_codec()
            spec = self._codec.specs.get(value)
            if spec is None:
                raise Refused(f"unknown message {value!r}: not in the DBC (or give an ID such as 0x123)")
            can_id = spec.frame_id
        else:
            raise Refused(f"{value!r} is not a CAN ID")
        if not 0 <= can_id <= 0x7FF:
            raise Refused(f"CAN ID 0x{can_id:X} is not an 11-bit ID (0..0x7FF)")
        return can_id

    def op_stats(self, req: dict) -> dict:
        _check_keys(req, {"window_ms"})
        bus = self._timed("stats")
        window_ns = int(_ms(req, "window_ms", 1000.0, lo=1.0, hi=float(MAX_WINDOW_MS)) * 1e6)
        st = bus.stats()
        self._sample((st.t_ns, st.bits_sent, st.busy_ns))
        # The newest sample at least a window old (or the oldest there is: a bus younger than the window).
        then = next((s for s in reversed(self._samples) if s[0] <= st.t_ns - window_ns), self._samples[0])
        span = st.t_ns - then[0]
        bits, busy = st.bits_sent - then[1], st.busy_ns - then[2]
        return {"t_ns": st.t_ns, "bitrate_bps": st.bitrate_bps, "bits_sent": st.bits_sent,
                "frames_sent": st.frames_sent, "busy_ns": st.busy_ns, "error_frames": st.error_frames,
                "bits_by_id": _by_id(st.bits_by_id), "frames_by_id": _by_id(st.frames_by_id),
                "window_ns": span, "window_bits": bits,
                "load_pct": 100.0 * bits * 1e9 / (span * st.bitrate_bps) if span > 0 else 0.0,
                "busy_pct": 100.0 * busy / span if span > 0 else 0.0}

    def _sample(self, usage: tuple[int, int, int]) -> None:
        """A (t_ns, bits_sent, busy_ns) sample (TimedBus.usage), at most one per SAMPLE_NS."""
        if not self._samples or usage[0] - self._samples[-1][0] >= SAMPLE_NS:
            self._samples.append(usage)

    def tick(self, now_ns: int) -> None:
        """Called by the loop: a sample of the bits sent and the busy time every SAMPLE_NS, for a window's load;
        a babbler whose babble is over leaves the model (its last row stays in `nodes`), so that a babble
        repeated every few milliseconds does not pile up nodes for the arbitration to scan."""
        if self.broker.bus is not None and (not self._samples or now_ns - self._samples[-1][0] >= SAMPLE_NS):
            self._sample(self.broker.bus.usage())
        while self._babblers and self._babblers[0][0] <= now_ns:
            _, node, name = heapq.heappop(self._babblers)
            self._retired[name] = {"name": name, "joined": False, **self._node_row(node), "retired": True}
            self.broker.bus.remove_node(node)
            self.broker.node_names.pop(node, None)

    def record(self, events, relay_ns: int) -> None:
        """Called by the loop with the model's events, handed on at `relay_ns`: while a trace runs, each frame
        delivered (its sender's tx_done, or its receivers' rx for a babbler, which has no client) once."""
        tr = self._trace
        if tr is None:
            return
        last, names = tr.last, self.broker.node_names
        for ev in events:
            if ev.kind != "tx_done" and ev.kind != "rx":
                continue
            key = (ev.t_ns, ev.sender)
            if key == last:
                continue
            last = key
            if len(tr.ids) >= MAX_TRACE_FRAMES:
                tr.lost += 1
                continue
            f = ev.frame
            tr.times.extend((ev.t_queued_ns, ev.t_start_ns, ev.t_ns, relay_ns))
            tr.ids.append(f.can_id | (CAN_EFF_FLAG if f.extended else 0) | (CAN_RTR_FLAG if f.remote else 0))
            tr.dlc.append(f.dlc)
            tr.data += f.data.ljust(8, b"\0")
            tr.nodes.append(tr.names.setdefault(names.get(ev.sender, "?"), len(tr.names)))
        tr.last = last

    def op_fault(self, req: dict) -> dict:
        bus = self._timed("fault")
        kind = req.get("kind")
        faults = {"corrupt": self._corrupt, "bus_off": self._bus_off, "stuck_dominant": self._stuck,
                  "babble": self._babble}
        if kind not in faults:
            raise Refused(f"unknown fault kind {kind!r}; choose from {', '.join(faults)}")
        now = time.monotonic_ns()
        return {"kind": kind, **faults[kind](bus, req, now)}

    def _window(self, req: dict, now: int, *, need_duration: bool) -> tuple[int, int | None]:
        start_ms = _ms(req, "start_ms", 0.0)
        duration_ms = _ms(req, "duration_ms", None, lo=0.001)
        if need_duration and duration_ms is None:
            raise Refused("duration_ms is needed")
        start = now + int(start_ms * 1e6)
        return start, None if duration_ms is None else start + int(duration_ms * 1e6)

    def _corrupt(self, bus, req: dict, now: int) -> dict:
        _check_keys(req, {"ids", "sender", "rate", "count", "start_ms", "duration_ms"})
        ids = req.get("ids")
        if ids is not None and not isinstance(ids, list):
            ids = [ids]
        can_ids = None if ids is None else [self._can_id(v) for v in ids]
        sender = None if req.get("sender") is None else self._node(req["sender"])
        rate = req.get("rate", 1.0)
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0.0 < rate <= 1.0:
            raise Refused(f"rate must be a number in (0, 1], not {rate!r}")
        count = req.get("count")
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise Refused(f"count must be a whole number of frames >= 1, not {count!r}")
        start, until = self._window(req, now, need_duration=False)
        bus.corrupt(ids=None if can_ids is None else frozenset(can_ids), sender=sender, rate=float(rate),
                    count=count, start_ns=start, until_ns=until)
        return {"ids": can_ids, "sender": req.get("sender"), "rate": rate, "count": count, "start_ns": start,
                "until_ns": until}

    def _bus_off(self, bus, req: dict, now: int) -> dict:
        _check_keys(req, {"node"})
        node = self._node(req.get("node"))
        st = bus.node(node)
        if level(st) == "bus_off":
            raise Refused(f"node {req['node']!r} is bus-off already")
        # Every transmit error costs 8: this many corrupted frames of its own take the node past 255.
        count = (canerror.BUS_OFF_LIMIT - 1 - st.tec) // 8 + 1
        bus.corrupt(ids=None, sender=node, rate=1.0, count=count, start_ns=now, until_ns=None)
        return {"node": req["node"], "count": count,
                "note": f"the node's next {count} transmissions fail; it goes bus-off as it sends"}

    def _stuck(self, bus, req: dict, now: int) -> dict:
        _check_keys(req, {"start_ms", "duration_ms"})
        start, until = self._window(req, now, need_duration=True)
        bus.stuck_dominant(start, until - start)
        return {"start_ns": start, "until_ns": until}

    def _babble(self, bus, req: dict, now: int) -> dict:
        _check_keys(req, {"id", "dlc", "start_ms", "duration_ms"})
        can_id = self._can_id(req.get("id"))
        dlc = req.get("dlc", 8)
        if isinstance(dlc, bool) or not isinstance(dlc, int) or not 0 <= dlc <= 8:
            raise Refused(f"dlc must be a whole number in [0, 8], not {dlc!r}")
        start, until = self._window(req, now, need_duration=True)
        node = bus.babble(can_id, dlc=dlc, start_ns=start, until_ns=until)
        name = self.broker.unique_name(f"babbler-0x{can_id:03X}")
        self.broker.node_names[node] = name
        self._retired.pop(name, None)   # a finished babbler's name is free again: the newest keeps it
        heapq.heappush(self._babblers, (until + _LINGER_BITS * 1_000_000_000 // bus.bitrate_bps, node, name))
        return {"node": name, "id": can_id, "dlc": dlc, "start_ns": start, "until_ns": until}

    def op_restart(self, req: dict) -> dict:
        _check_keys(req, {"node"})
        bus = self._timed("restart")
        node = self._node(req.get("node"))
        st = bus.node(node)
        if level(st) != "bus_off" or st.recovering:
            raise Refused(f"node {req['node']!r} is {'recovering' if st.recovering else level(st)}: only a bus-off "
                          "node restarts")
        bus.restart(node, time.monotonic_ns())
        return {"node": req["node"]}

    def op_trace(self, req: dict) -> dict:
        """start=true: record every frame delivered from now on (a new trace). Otherwise the frames recorded
        whose end of frame is after since_ns (default all), as columns; stop=true ends the trace as well."""
        _check_keys(req, {"start", "stop", "since_ns"})
        self._timed("trace")
        since = req.get("since_ns", 0)
        if isinstance(since, bool) or not isinstance(since, int) or since < 0:
            raise Refused(f"since_ns must be a whole number of ns >= 0, not {since!r}")
        if req.get("start"):
            self._trace = _Trace()
            return {"recording": True, "t_ns": time.monotonic_ns()}
        tr = self._trace
        if tr is None:
            raise Refused("no trace is recording: start one with start=true")
        first = bisect.bisect_right(tr.times[2::4], since)   # delivered in order: the ends ascend
        names = {i: name for name, i in tr.names.items()}
        out = {name: tr.times[k::4][first:].tolist() for k, name in enumerate(TRACE_COLUMNS[:4])}
        out.update(id=tr.ids[first:].tolist(), dlc=tr.dlc[first:].tolist(),
                   data=[tr.data[8 * i:8 * i + n].hex() for i, n in enumerate(tr.dlc) if i >= first],
                   node=[names[i] for i in tr.nodes[first:]])
        out.update(frames=len(tr.ids) - first, lost=tr.lost, recording=not req.get("stop"))
        if req.get("stop"):
            self._trace = None
        return out


# The trace's columns: the model's times of each frame (queued at its node, start of frame, end of frame as its
# records carry it), when the broker woke and handed it on, and the frame (data as hex) and its sender.
TRACE_COLUMNS = ("t_queued_ns", "t_start_ns", "t_end_ns", "t_relay_ns", "id", "dlc", "data", "node")


def level(st) -> str:
    """A node's level in the words of hil.canerror.ErrorState: active, warning, passive or bus_off."""
    state = st.state.value
    if state == "bus_off":
        return "bus_off"
    if state == "error_passive":
        return "passive"
    return "warning" if st.warning else "active"


def _by_id(table: dict[int, int]) -> dict[str, int]:
    """A per-ID table with "0x..." keys (29-bit IDs carry CAN_EFF_FLAG, 0x80000000, as SocketCAN's can_id)."""
    return {f"0x{k:03X}": v for k, v in sorted(table.items())}
