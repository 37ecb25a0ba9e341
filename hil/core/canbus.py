"""A bit-timed classic CAN bus (ISO 11898-1) as a pure event model: frames, arbitration, fault confinement.

No clock, socket or thread: the caller passes monotonic times in ns, `submit()`s frames, and calls
`advance(now_ns)` to get the `BusEvent`s due up to then, in time order; `next_event_ns()` says when to call
next (it may name a time at which only a transmission starts and no event comes out).

Time. One bit lasts 1e9 / bitrate ns. Times inside a busy stretch are computed from a bit count since the
stretch's first SOF (an epoch): t = epoch + round(bits * 1e9 / bitrate), so back-to-back frames never drift.
A transmission that starts off that grid (submitted to an idle bus) opens a new epoch.

Frames and arbitration. Every node has one strict FIFO: only its head frame contends, so a node can hold
its own urgent frame behind a slow one, as one SocketCAN socket's queue does. When the bus falls idle
(after the intermission) all pending heads arbitrate and the smallest `arbitration_key` wins (standard
before extended of the same base ID, data before remote); a frame on the wire is never pre-empted and a
frame submitted meanwhile waits for the next idle. A frame submitted to an idle bus starts at once; frames
submitted at the same instant before the `advance()` that reaches it arbitrate together. Two heads with
the same arbitration field are settled by the lower node number (real controllers would both win and
collide in the control or data field; we leave that out). A frame of L bits (`frame_length_bits`) started
at t0 is delivered at the end of EOF, t0 + (L - 3) bits: an "rx" to every other node that is not bus-off and
a "tx_done" to the sender (the frame has left its FIFO); the bus is idle at t0 + L bits. The bus always has
an acknowledging node (as though an interface in normal mode were attached), so there are no ACK errors.
Internal babbling nodes get no "rx"/"tx_done" events (no client); their counters still move.

Transmit queue. A node holds its controller's transmit buffer (the FIFO head) plus `tx_queue_frames` more;
a submit beyond that returns False and counts `enobufs` (the caller answers ENOBUFS). The default, 10, is the
txqueuelen the Linux CAN device layer gives a real controller (`can_setup()`); vcan has txqueuelen 0 and no
queue at all because it has no wire time.

Fault confinement (ISO 11898-1). An error found by the transmitter adds 8 to its TEC, one found by a
receiver adds 1 to its REC; a frame sent without error takes 1 from the sender's TEC, a frame received takes
1 from each receiver's REC, and a REC above 127 falls to 119 (the standard allows 119..127; 119 keeps the
node error-active through one further error). REC stops at 255, the width of a controller's counter. A
node is error-passive while TEC or REC is above 127 and error-active again when both are 127 or less; at 96
it reaches the warning limit (SocketCAN's CAN_ERR_CRTL_*_WARNING): it stays error-active and a "state" event
with error "warning" says so. Each change of that level (active, warning, passive, bus_off) is a "state"
event named after the new level. TEC above 255 is bus-off: the node leaves the bus and its whole FIFO is
flushed, as in Linux, where bus-off drops the carrier, the qdisc is reset, and the frame in the
controller is flushed on restart. `submit()` to a bus-off node returns False and counts `dropped_bus_off`;
note that a SocketCAN write in that state succeeds and the frame is silently dropped (the noop qdisc
answers NET_XMIT_CN, which send() reports as success), so the caller chooses what to tell its client.

Restart and recovery. A bus-off node restarts `restart_ns` after bus-off (SocketCAN's restart-ms; 0 means
only a manual `restart()`), with a "state"/"restarted" event. It then stays BUS_OFF with `recovering` set
until it has seen 128 runs of 11 consecutive recessive bits: every maximal recessive stretch of r bits after
the restart counts r // 11 (a frame's ACK delimiter, EOF and intermission are exactly 11; an error frame's
delimiter and intermission are 11; idle time counts 1 per 11 bits). Then it is error-active with TEC = REC
= 0 ("state"/"active"), at the instant the 128th run completes, and may send again.

Error frames. `corrupt()` rules pick transmissions (by ID, sender, time window, rate, count; seeded and
deterministic). A picked transmission suffers a bit error at a wire position p (stuff bits counted, SOF =
0) in its data or CRC field, seeded unless the rule fixes it (`at_bit`, clamped into that field). The
transmitter sees it at the end of bit p ("error", "bit", TEC + 8) and sends its error flag (6 bits; a
passive flag if it is error-passive); the receivers find a stuff error at the flag's sixth bit, 6 bits
later ("error", "stuff", REC + 1) and flag in turn (the acknowledging node is error-active, so the flags
always superpose to 12 bits). Rule 2's REC + 8 never applies here: the receivers' flags all end together.
Then come the 8-bit error delimiter and the intermission: the bus is idle p + 24 bits after the SOF. Nobody
receives the frame; it stays at the head of its sender's FIFO and contends again (if it then gets through,
it is received exactly once). After any transmission of its own, frame or error frame, a node that is
error-passive when the bus falls idle waits 8 more bit times (suspend transmission) before it may start.

Stuck dominant. `stuck_dominant(start, duration)` holds the bus dominant: nothing is sent or received. A
frame on the wire is lost (it stays queued). Every node that has a pending frame at the onset counts as a
transmitter (it would be on the wire at the next idle, which never comes): a bit error at the onset (TEC +
8), then TEC + 8 after the 14th dominant bit after its error flag began and after every 8 more, so it is
bus-off 254 bits after an onset at TEC 0. Every other node is a receiver: a stuff error 6 bits into the
fault (REC + 1), then REC + 8 after 14 bits from its flag and every 8 more (until 255). When the fault ends
the bus is recessive: error delimiter and intermission, 11 bits, then the pending frames contend again.

Babble. `babble()` adds an internal node whose FIFO always holds one more frame with the given ID from
start_ns until until_ns (a frame on the wire at until_ns still completes).

Statistics. `stats()` is a snapshot at the last `advance()` time: bits and frames sent (total and per ID key:
the ID, with 0x80000000 set for 29-bit IDs, as SocketCAN's CAN_EFF_FLAG), time the bus was not idle
(frames, error frames, stuck time), error frames, and every node's counters. `load_pct(since)` of one
snapshot against an earlier one is the load over that window counted as `canbusload -e` counts it (bits of
the frames delivered in the window over the bits the window holds).
"""

from __future__ import annotations

import enum
import heapq
from collections import deque
from dataclasses import dataclass

from .canframe import (
    Frame,
    arbitration_rank,
    data_field_start,
    frame_bitstream,
    frame_length_bits,
    id_key,
    stuffed_index,
)
from .rng import SplitMix64

BITRATE_MAX_BPS = 1_000_000
DEFAULT_TX_QUEUE_FRAMES = 10
WARNING_LIMIT = 96
PASSIVE_LIMIT = 127
BUS_OFF_LIMIT = 255
REC_MAX = 255
REC_AFTER_PASSIVE = 119
RECOVERY_RUNS = 128
RECOVERY_RUN_BITS = 11
SUSPEND_BITS = 8
_NS = 1_000_000_000


class NodeState(enum.Enum):
    ERROR_ACTIVE = "error_active"
    ERROR_PASSIVE = "error_passive"
    BUS_OFF = "bus_off"


@dataclass(frozen=True, slots=True)
class BusEvent:
    """Something the caller must act on at t_ns: kind "rx", "tx_done", "error" or "state" (see the module)."""

    kind: str
    t_ns: int
    node: int
    frame: Frame | None = None
    sender: int | None = None
    t_queued_ns: int | None = None
    t_start_ns: int | None = None
    state: NodeState | None = None
    tec: int = 0
    rec: int = 0
    error: str | None = None


@dataclass(frozen=True, slots=True)
class NodeStatus:
    name: str
    state: NodeState
    tec: int
    rec: int
    warning: bool
    recovering: bool
    queued: int
    tx_frames: int
    rx_frames: int
    tx_errors: int
    rx_errors: int
    enobufs: int
    dropped_bus_off: int
    flushed: int
    bus_offs: int
    restarts: int
    babbler: bool


@dataclass(frozen=True, slots=True)
class BusStats:
    t_ns: int
    bitrate_bps: int
    bits_sent: int
    frames_sent: int
    bits_by_id: dict[int, int]
    frames_by_id: dict[int, int]
    busy_ns: int
    error_frames: int
    nodes: dict[int, NodeStatus]

    def _window_ns(self, since: BusStats) -> int:
        if since.t_ns >= self.t_ns:
            raise ValueError("the earlier snapshot must be older than this one")
        return self.t_ns - since.t_ns

    def load_pct(self, since: BusStats) -> float:
        """Load between `since` and this snapshot, from the bits of the frames delivered in between."""
        return 100.0 * (self.bits_sent - since.bits_sent) * _NS / (self._window_ns(since) * self.bitrate_bps)

    def busy_pct(self, since: BusStats) -> float:
        """Share of the window the bus was not idle (error frames and stuck time included)."""
        return 100.0 * (self.busy_ns - since.busy_ns) / self._window_ns(since)


@dataclass(slots=True)
class _Entry:
    frame: Frame
    t_queued_ns: int
    rank: int
    bits: int      # frame_length_bits, once: a frame's data changes every cycle, so no cache would hit


@dataclass(slots=True)
class _Rule:
    ids: frozenset[int] | None
    sender: int | None
    rate: float
    count: int | None
    start_ns: int
    until_ns: int | None
    at_bit: int | None
    fired: int = 0


@dataclass(slots=True, eq=False)
class _Activity:
    """What occupies the bus: a frame, an error frame, or the delimiter after a stuck-dominant fault."""

    start_ns: int
    start_bit: int
    entry: _Entry | None
    sender: int | None
    receivers: tuple[int, ...]
    transmitters: tuple[int, ...]
    end_bit: int = 0
    cancelled: bool = False


@dataclass(slots=True, eq=False)
class _Node:
    index: int
    name: str
    fifo: deque[_Entry]
    state: NodeState = NodeState.ERROR_ACTIVE
    level: str = "active"
    tec: int = 0
    rec: int = 0
    eligible_ns: int = 0
    recovering: bool = False
    recover_from_ns: int = 0
    runs: int = 0
    babble_frame: Frame | None = None
    babble_until_ns: int = 0
    tx_frames: int = 0
    rx_frames: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    enobufs: int = 0
    dropped_bus_off: int = 0
    flushed: int = 0
    bus_offs: int = 0
    restarts: int = 0


class TimedBus:
    """One classic CAN bus: nodes, their transmit FIFOs, the wire, and injected faults (see the module)."""

    def __init__(self, bitrate_bps: int, *, tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES, restart_ns: int = 0,
                 seed: int = 0) -> None:
        if not isinstance(bitrate_bps, int) or not 1 <= bitrate_bps <= BITRATE_MAX_BPS:
            raise ValueError(f"bitrate_bps must be an integer in 1..{BITRATE_MAX_BPS} bit/s, got {bitrate_bps!r}")
        if tx_queue_frames < 0:
            raise ValueError(f"tx_queue_frames must be 0 or more, got {tx_queue_frames}")
        if restart_ns < 0:
            raise ValueError(f"restart_ns must be 0 (manual restart) or more, got {restart_ns}")
        self.bitrate_bps = bitrate_bps
        self._txq = tx_queue_frames
        self._restart_ns = restart_ns
        self._rng = SplitMix64(seed)
        self._nodes: dict[int, _Node] = {}
        self._next_index = 0
        self._agenda: list[tuple] = []
        self._seq = 0
        self._now = 0
        self._epoch_ns = 0
        self._idle_ns: int | None = 0
        self._idle_bit: int | None = None
        self._cur: _Activity | None = None
        self._run_from: int | None = 0
        self._recovering: set[int] = set()
        self._rules: list[_Rule] = []
        self._stuck_from = 0
        self._stuck_end: int | None = None
        self._stuck_gen = 0
        self._stuck_tx: tuple[int, ...] = ()
        self._bits_sent = self._frames_sent = self._busy_ns = self._error_frames = 0
        self._bits_by_id: dict[int, int] = {}
        self._frames_by_id: dict[int, int] = {}

    def _after(self, t0: int, bits: int) -> int:
        return t0 + (bits * 2 * _NS + self.bitrate_bps) // (2 * self.bitrate_bps)

    def _t(self, bit: int) -> int:
        return self._after(self._epoch_ns, bit)

    def _bits_between(self, t0: int, t1: int) -> int:
        return (t1 - t0) * self.bitrate_bps // _NS

    def _grid_bit(self, t: int) -> int:
        """The bit index of `t` on the current epoch when it lies on it after the last idle, else a new epoch."""
        if self._idle_bit is not None:
            k = ((t - self._epoch_ns) * self.bitrate_bps * 2 + _NS) // (2 * _NS)
            if k >= self._idle_bit and self._t(k) == t:
                return k
        self._epoch_ns = t
        return 0

    def _push(self, t: int, kind: str, arg: object, prio: int = 0) -> None:
        self._seq += 1
        heapq.heappush(self._agenda, (t, prio, self._seq, kind, arg))

    def add_node(self, name: str) -> int:
        index = self._next_index
        self._next_index += 1
        self._nodes[index] = _Node(index, name, deque(), eligible_ns=self._now)
        return index

    def remove_node(self, node: int) -> None:
        """The node leaves; a frame of its own already on the wire still completes (without a tx_done)."""
        self._get(node)
        del self._nodes[node]
        self._recovering.discard(node)

    def _get(self, node: int) -> _Node:
        try:
            return self._nodes[node]
        except KeyError:
            raise ValueError(f"no node {node} on this bus") from None

    def node(self, node: int) -> NodeStatus:
        n = self._get(node)
        return NodeStatus(
            name=n.name, state=n.state, tec=n.tec, rec=n.rec, warning=n.level == "warning",
            recovering=n.recovering, queued=len(n.fifo), tx_frames=n.tx_frames, rx_frames=n.rx_frames,
            tx_errors=n.tx_errors, rx_errors=n.rx_errors, enobufs=n.enobufs, dropped_bus_off=n.dropped_bus_off,
            flushed=n.flushed, bus_offs=n.bus_offs, restarts=n.restarts, babbler=n.babble_frame is not None)

    def submit(self, node: int, frame: Frame, now_ns: int) -> bool:
        """Queue `frame` at `node`; False when its FIFO is full (ENOBUFS) or the node is bus-off."""
        n = self._get(node)
        if n.state is NodeState.BUS_OFF:
            n.dropped_bus_off += 1
            return False
        if len(n.fifo) > self._txq:
            n.enobufs += 1
            return False
        n.fifo.append(_Entry(frame, max(now_ns, self._now), arbitration_rank(frame), frame_length_bits(frame)))
        return True

    def restart(self, node: int, now_ns: int) -> None:
        """Manual restart of a bus-off node (`ip link set ... type can restart`); ValueError otherwise."""
        n = self._get(node)
        if n.state is not NodeState.BUS_OFF or n.recovering:
            raise ValueError(f"node {node} ({n.name}) is not bus-off, or already recovering")
        self._push(max(now_ns, self._now), "restart", (node, None))

    def corrupt(self, *, ids: frozenset[int] | None = None, sender: int | None = None, rate: float = 1.0,
                count: int | None = None, start_ns: int = 0, until_ns: int | None = None,
                at_bit: int | None = None) -> None:
        """Corrupt matching transmissions that start in [start_ns, until_ns): each with probability `rate`,
        at most `count` in all; the bit error falls at wire bit `at_bit` (clamped into the data/CRC field)
        or at a seeded position there."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"rate must be within 0..1, got {rate}")
        if count is not None and count < 0:
            raise ValueError(f"count must be 0 or more, got {count}")
        self._rules.append(_Rule(None if ids is None else frozenset(ids), sender, rate, count, start_ns, until_ns,
                                 at_bit))

    def stuck_dominant(self, start_ns: int, duration_ns: int) -> None:
        if duration_ns <= 0:
            raise ValueError(f"duration_ns must be positive, got {duration_ns}")
        start = max(start_ns, self._now)
        self._push(start, "stuck_on", start + duration_ns, prio=9)

    def babble(self, can_id: int, *, dlc: int = 8, start_ns: int = 0, until_ns: int, extended: bool = False,
               data: bytes | None = None) -> int:
        """An internal node sending `can_id` back to back from start_ns to until_ns; returns its node number."""
        frame = Frame(can_id, extended=extended, dlc=dlc, data=bytes(dlc) if data is None else data)
        index = self.add_node(f"babbler {can_id:#x}")
        n = self._nodes[index]
        n.babble_frame, n.babble_until_ns = frame, until_ns
        n.fifo.append(_Entry(frame, max(start_ns, self._now), arbitration_rank(frame), frame_length_bits(frame)))
        return index

    def _next(self) -> tuple[int | None, int, _Node | None]:
        """The earliest of the agenda (0), a recovery (1) and the next start of frame (2, with its winner);
        on a tie in that order."""
        t = self._agenda[0][0] if self._agenda else None
        source, winner = 0, None
        if self._recovering:
            t_recover = self._recovery_ns()
            if t_recover is not None and (t is None or t_recover < t):
                t, source = t_recover, 1
        if self._idle_ns is not None:
            arb = self._arbitration()
            if arb is not None and (t is None or arb[0] < t):
                (t, winner), source = arb, 2
        return t, source, winner

    def next_event_ns(self) -> int | None:
        return self._next()[0]

    def advance(self, now_ns: int) -> list[BusEvent]:
        events: list[BusEvent] = []
        while True:
            t, source, winner = self._next()
            if t is None or t > now_ns:
                break
            if source == 0:
                _, _, _, kind, arg = heapq.heappop(self._agenda)
                self._dispatch(kind, arg, t, events)
            elif source == 1:
                self._recover(t, events)
            else:
                self._start(t, winner)
        self._now = max(self._now, now_ns)
        return events

    def _dispatch(self, kind: str, arg, t: int, events: list[BusEvent]) -> None:
        if isinstance(arg, _Activity) and arg.cancelled:
            return
        if kind == "deliver":
            self._deliver(arg, t, events)
        elif kind == "idle":
            self._idle(arg, t)
        elif kind == "error_tx":
            self._error_tx(arg, t, events)
        elif kind == "error_rx":
            for index in arg.receivers:
                self._rx_error(index, t, events)
        elif kind == "restart":
            self._begin_recovery(arg, t, events)
        elif kind == "stuck_on":
            self._stuck_on(t, arg, events)
        elif kind == "stuck_off":
            self._stuck_off(t)
        elif kind == "stuck_rx":
            gen, index = arg
            if gen == self._stuck_gen and self._stuck_end is not None and index in self._nodes:
                self._rx_error(index, t, events)
                self._push(self._after(t, 14), "tick", (gen, index, t, 0, False))
        elif kind == "tick":
            self._tick(arg, t, events)

    def _pending(self, n: _Node, t: int) -> bool:
        return (n.state is not NodeState.BUS_OFF and bool(n.fifo) and n.fifo[0].t_queued_ns <= t
                and (n.babble_frame is None or t < n.babble_until_ns))

    def _arbitration(self) -> tuple[int, _Node] | None:
        """On the idle bus: when the next frame starts and whose it is. Each node may start its FIFO's head once
        it is queued, the node eligible (an error-passive node's suspend) and the bus idle; of the nodes that
        can start earliest the lowest arbitration rank wins (then the lowest node number). None: nobody sends."""
        idle = self._idle_ns
        best_t, best_key, winner = 0, None, None
        for n in self._nodes.values():
            if n.state is NodeState.BUS_OFF or not n.fifo:
                continue
            head = n.fifo[0]
            t = max(head.t_queued_ns, n.eligible_ns, idle)
            if n.babble_frame is not None and t >= n.babble_until_ns:
                continue
            if winner is None or t < best_t or (t == best_t and (head.rank, n.index) < best_key):
                best_t, best_key, winner = t, (head.rank, n.index), n
        return None if winner is None else (best_t, winner)

    def _start(self, t: int, winner: _Node) -> None:
        entry = winner.fifo[0]
        bit0 = self._grid_bit(t)
        self._close_run(t)
        receivers = tuple(i for i, n in self._nodes.items()
                          if i != winner.index and n.state is not NodeState.BUS_OFF)
        act = _Activity(t, bit0, entry, winner.index, receivers, (winner.index,))
        rule = self._pick_rule(winner.index, entry.frame, t)
        if rule is None:
            length = entry.bits
            self._push(self._t(bit0 + length - 3), "deliver", act)
            tail, end = length - 11, length
        else:
            pos = self._error_position(entry.frame, rule)
            self._push(self._t(bit0 + pos + 1), "error_tx", act)
            self._push(self._t(bit0 + pos + 7), "error_rx", act)
            tail, end = pos + 13, pos + 24
        act.end_bit = bit0 + end
        self._push(self._t(act.end_bit), "idle", act)
        self._run_from = self._t(bit0 + tail)
        self._idle_ns = None
        self._cur = act

    def _pick_rule(self, sender: int, frame: Frame, t: int) -> _Rule | None:
        for rule in self._rules:
            if ((rule.ids is None or frame.can_id in rule.ids) and (rule.sender is None or rule.sender == sender)
                    and rule.start_ns <= t and (rule.until_ns is None or t < rule.until_ns)
                    and (rule.count is None or rule.fired < rule.count)
                    and (rule.rate >= 1.0 or self._rng.random() < rule.rate)):
                rule.fired += 1
                return rule
        return None

    def _error_position(self, frame: Frame, rule: _Rule) -> int:
        bits = frame_bitstream(frame)
        lo, hi = stuffed_index(bits, data_field_start(frame)), stuffed_index(bits, len(bits) - 1)
        if rule.at_bit is not None:
            return min(max(rule.at_bit, lo), hi)
        return lo + self._rng.next() % (hi - lo + 1)

    def _event(self, kind: str, t: int, n: _Node, act: _Activity | None = None, error: str | None = None,
               ) -> BusEvent:
        if act is None or act.entry is None:
            return BusEvent(kind, t, n.index, state=n.state, tec=n.tec, rec=n.rec, error=error)
        return BusEvent(kind, t, n.index, act.entry.frame, act.sender, act.entry.t_queued_ns, act.start_ns,
                        n.state, n.tec, n.rec, error)

    def _deliver(self, act: _Activity, t: int, events: list[BusEvent]) -> None:
        entry = act.entry
        key = id_key(entry.frame)
        length = entry.bits
        self._bits_sent += length
        self._frames_sent += 1
        self._bits_by_id[key] = self._bits_by_id.get(key, 0) + length
        self._frames_by_id[key] = self._frames_by_id.get(key, 0) + 1
        sender = self._nodes.get(act.sender)
        if sender is not None and sender.fifo and sender.fifo[0] is entry:
            sender.fifo.popleft()
            sender.tx_frames += 1
            sender.tec = max(0, sender.tec - 1)
            if sender.babble_frame is None:
                events.append(self._event("tx_done", t, sender, act))
            elif t < sender.babble_until_ns:
                sender.fifo.append(_Entry(sender.babble_frame, t, entry.rank, entry.bits))
            if sender.level != "active":   # a counter that fell cannot raise an error-active node's level
                self._settle(sender, t, events)
        for index in act.receivers:
            n = self._nodes.get(index)
            if n is None or n.state is NodeState.BUS_OFF:
                continue
            n.rec = REC_AFTER_PASSIVE if n.rec > PASSIVE_LIMIT else max(0, n.rec - 1)
            n.rx_frames += 1
            if n.babble_frame is None:
                events.append(self._event("rx", t, n, act))
            if n.level != "active":
                self._settle(n, t, events)

    def _idle(self, act: _Activity, t: int) -> None:
        self._busy_ns += t - act.start_ns
        self._cur = None
        self._idle_ns, self._idle_bit = t, act.end_bit
        for index in act.transmitters:
            n = self._nodes.get(index)
            if n is not None and n.state is NodeState.ERROR_PASSIVE:
                n.eligible_ns = self._t(act.end_bit + SUSPEND_BITS)

    def _error_tx(self, act: _Activity, t: int, events: list[BusEvent]) -> None:
        self._error_frames += 1
        n = self._nodes.get(act.sender)
        if n is not None and n.state is not NodeState.BUS_OFF:
            n.tec += 8
            n.tx_errors += 1
            events.append(self._event("error", t, n, act, "bit"))
            self._settle(n, t, events)

    def _rx_error(self, index: int, t: int, events: list[BusEvent]) -> None:
        n = self._nodes.get(index)
        if n is not None and n.state is not NodeState.BUS_OFF:
            n.rec = min(REC_MAX, n.rec + 1)
            n.rx_errors += 1
            events.append(self._event("error", t, n, None, "stuff"))
            self._settle(n, t, events)

    def _settle(self, n: _Node, t: int, events: list[BusEvent]) -> None:
        """Move `n` to the level its counters say, with a "state" event when the level changes."""
        if n.state is NodeState.BUS_OFF:
            return
        if n.tec > BUS_OFF_LIMIT:
            n.state, n.level = NodeState.BUS_OFF, "bus_off"
            n.bus_offs += 1
            n.flushed += len(n.fifo)
            n.fifo.clear()
            if self._restart_ns:
                self._push(t + self._restart_ns, "restart", (n.index, n.bus_offs))
            events.append(self._event("state", t, n, None, "bus_off"))
            return
        if n.tec > PASSIVE_LIMIT or n.rec > PASSIVE_LIMIT:
            level = "passive"
        elif n.tec >= WARNING_LIMIT or n.rec >= WARNING_LIMIT:
            level = "warning"
        else:
            level = "active"
        if level != n.level:
            n.level = level
            n.state = NodeState.ERROR_PASSIVE if level == "passive" else NodeState.ERROR_ACTIVE
            events.append(self._event("state", t, n, None, level))

    def _begin_recovery(self, arg: tuple[int, int | None], t: int, events: list[BusEvent]) -> None:
        index, episode = arg
        n = self._nodes.get(index)
        if n is None or n.state is not NodeState.BUS_OFF or n.recovering:
            return
        if episode is not None and episode != n.bus_offs:
            return
        n.recovering, n.recover_from_ns, n.runs = True, t, 0
        n.restarts += 1
        self._recovering.add(index)
        events.append(self._event("state", t, n, None, "restarted"))

    def _recovery_ns(self) -> int | None:
        """When the first recovering node completes its 128 runs, if the bus stays recessive until then."""
        if self._run_from is None or not self._recovering:
            return None
        best = None
        for index in self._recovering:
            n = self._nodes[index]
            bits = (RECOVERY_RUNS - n.runs) * RECOVERY_RUN_BITS
            t = max(self._run_from, n.recover_from_ns) + -(-bits * _NS // self.bitrate_bps)
            best = t if best is None or t < best else best
        return best

    def _recover(self, t: int, events: list[BusEvent]) -> None:
        for index in sorted(self._recovering):
            n = self._nodes[index]
            t0 = max(self._run_from, n.recover_from_ns)
            if n.runs + self._bits_between(t0, t) // RECOVERY_RUN_BITS < RECOVERY_RUNS:
                continue
            self._recovering.discard(index)
            n.recovering, n.runs = False, 0
            n.tec = n.rec = 0
            n.state, n.level = NodeState.ERROR_ACTIVE, "active"
            n.eligible_ns = t
            if n.babble_frame is not None and t < n.babble_until_ns:
                n.fifo.append(_Entry(n.babble_frame, t, arbitration_rank(n.babble_frame),
                                     frame_length_bits(n.babble_frame)))
            events.append(self._event("state", t, n, None, "active"))

    def _close_run(self, t: int) -> None:
        """A dominant bit at `t` ends the recessive stretch: credit each recovering node its 11-bit runs."""
        if self._run_from is not None:
            for index in self._recovering:
                n = self._nodes[index]
                t0 = max(self._run_from, n.recover_from_ns)
                if t > t0:
                    n.runs += self._bits_between(t0, t) // RECOVERY_RUN_BITS
        self._run_from = None

    def _stuck_on(self, t: int, end: int, events: list[BusEvent]) -> None:
        if self._stuck_end is not None:
            if end > self._stuck_end:
                self._stuck_end = end
                self._push(end, "stuck_off", None, prio=5)
            return
        if self._cur is not None:
            self._cur.cancelled = True
            self._busy_ns += t - self._cur.start_ns
            self._cur = None
        self._close_run(t)
        self._idle_ns = self._idle_bit = None
        self._stuck_from, self._stuck_end = t, end
        self._push(end, "stuck_off", None, prio=5)
        self._error_frames += 1
        gen, transmitters = self._stuck_gen, []
        for n in list(self._nodes.values()):
            if n.state is NodeState.BUS_OFF:
                continue
            if self._pending(n, t):
                transmitters.append(n.index)
                n.tec += 8
                n.tx_errors += 1
                events.append(self._event("error", t, n, None, "bit"))
                self._settle(n, t, events)
                self._push(self._after(t, 14), "tick", (gen, n.index, t, 0, True))
            else:
                self._push(self._after(t, 6), "stuck_rx", (gen, n.index))
        self._stuck_tx = tuple(transmitters)

    def _tick(self, arg: tuple, t: int, events: list[BusEvent]) -> None:
        gen, index, base, k, transmitter = arg
        n = self._nodes.get(index)
        if gen != self._stuck_gen or self._stuck_end is None or t > self._stuck_end or n is None:
            return
        if n.state is NodeState.BUS_OFF or (not transmitter and n.rec >= REC_MAX):
            return
        if transmitter:
            n.tec += 8
        else:
            n.rec = min(REC_MAX, n.rec + 8)
        self._settle(n, t, events)
        self._push(self._after(base, 14 + 8 * (k + 1)), "tick", (gen, index, base, k + 1, transmitter))

    def _stuck_off(self, t: int) -> None:
        if self._stuck_end is None or t < self._stuck_end:
            return
        self._busy_ns += t - self._stuck_from
        self._stuck_end = None
        self._stuck_gen += 1
        self._epoch_ns = t
        # error delimiter (8) and intermission (3), recessive
        act = _Activity(t, 0, None, None, (), self._stuck_tx, end_bit=RECOVERY_RUN_BITS)
        self._run_from = t
        self._cur = act
        self._push(self._t(act.end_bit), "idle", act)

    def usage(self) -> tuple[int, int, int]:
        """(now, bits sent, busy ns) as stats() has them, without its copies: a load sample for the hot path."""
        busy = self._busy_ns
        if self._cur is not None:
            busy += max(0, self._now - self._cur.start_ns)
        elif self._stuck_end is not None:
            busy += max(0, self._now - self._stuck_from)
        return self._now, self._bits_sent, busy

    def stats(self) -> BusStats:
        _, _, busy = self.usage()
        return BusStats(
            t_ns=self._now, bitrate_bps=self.bitrate_bps, bits_sent=self._bits_sent, frames_sent=self._frames_sent,
            bits_by_id=dict(self._bits_by_id), frames_by_id=dict(self._frames_by_id), busy_ns=busy,
            error_frames=self._error_frames, nodes={i: self.node(i) for i in self._nodes})
