"""Faults on the wire of a timed local bus (pure): what `hil inject` asks the broker's control socket for (the
"fault" op of hil.brokerctl; hil.faults.wire sends each one when its window opens).

The broker's bus model (hil.core.canbus) carries them out bit by bit:

========  ==========================================================================================================
kind      what the bus does
========  ==========================================================================================================
biterr    a bit error in each chosen transmission: the sender sees it (TEC + 8) and sends an error flag, every
          receiver finds a stuff error (REC + 1), nobody receives the frame, and the sender sends it again at the
          next idle (automatic retransmission; each good transmission takes 1 off its TEC)
busoff    the node's next transmissions all fail until its TEC passes 255: bus-off, its transmit queue flushed;
          it restarts after the broker's restart-ms and is back once it has seen 128 x 11 recessive bits
stuck     the bus held dominant: nothing is sent or received; a node with a frame pending goes bus-off after 254
          bits, the others count receive errors; when it ends, the pending frames contend again
saturate  a babbling node sends one ID back to back: every frame of a higher ID waits for ever, every frame of a
          lower ID waits at most for the one babbler frame on the wire when it was queued
========  ==========================================================================================================

Windows count as the frame faults' do (SPEC_HELP). The broker keeps a fault after `hil inject` has ended, so each
one names its end: a window's END, a duration or a count (bus-off ends by itself, through the restart).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import ClassVar

from hil.core.codec import Codec
from hil.faults.core.spec import FaultSpecError, Window, fraction, ids_of, parse_time_ns, parse_window, whole

STUCK_MAX_NS = 60_000_000_000
_NODE = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")

WIRE_KINDS = {
    "biterr": "biterr:TARGET[:PCT[:N]]  a bit error in PCT (default 100%) of TARGET's transmissions, at most N: "
              "error frame, retransmission, the sender's TEC +8 each (TARGET: an ID, a message, sensors, commands, "
              "all, or any for every frame)",
    "busoff": "busoff:NODE@T       NODE (a node on the bus: plant, controller, ...) driven bus-off at T",
    "stuck": "stuck[:MS]@START[-END]  the bus stuck dominant for MS (or from START to END)",
    "saturate": "saturate:ID[:DLC]@START-END  a babbling node sending ID (a number or a message) back to back",
}


@dataclass(frozen=True, slots=True)
class WireFault:
    """One request to the broker, made when `window` opens."""

    kind: ClassVar[str] = "wire"
    window: Window

    def request(self) -> dict:
        """The broker's "fault" request (its kind and arguments; hil.busctl.fault), starting at once."""
        raise NotImplementedError

    def nodes(self) -> frozenset[str]:
        """The bus nodes this fault names (they must be on the bus)."""
        return frozenset()

    def _duration_ms(self) -> float | None:
        w = self.window
        return None if w.end_ns is None else (w.end_ns - w.start_ns) / 1e6


@dataclass(frozen=True, slots=True)
class BitErrors(WireFault):
    kind: ClassVar[str] = "biterr"
    ids: frozenset[int] | None = None   # None: every frame
    rate: float = 1.0
    count: int | None = None

    def request(self) -> dict:
        return {"kind": "corrupt", "ids": None if self.ids is None else sorted(self.ids), "rate": self.rate,
                "count": self.count, "duration_ms": self._duration_ms()}


@dataclass(frozen=True, slots=True)
class BusOff(WireFault):
    kind: ClassVar[str] = "busoff"
    node: str = ""

    def request(self) -> dict:
        return {"kind": "bus_off", "node": self.node}

    def nodes(self) -> frozenset[str]:
        return frozenset({self.node})


@dataclass(frozen=True, slots=True)
class StuckDominant(WireFault):
    kind: ClassVar[str] = "stuck"
    duration_ns: int = 0

    def request(self) -> dict:
        return {"kind": "stuck_dominant", "duration_ms": self.duration_ns / 1e6}


@dataclass(frozen=True, slots=True)
class Saturate(WireFault):
    kind: ClassVar[str] = "saturate"
    can_id: int = 0
    dlc: int = 8

    def request(self) -> dict:
        return {"kind": "babble", "id": self.can_id, "dlc": self.dlc, "duration_ms": self._duration_ms()}


def _window(text: str | None) -> Window:
    """`@START-END`, `@START-` or `@START` (a wire fault may be an instant)."""
    if text is None:
        return Window()
    return parse_window(text) if "-" in text else Window(parse_time_ns(text))


def _can_id(codec: Codec, text: str) -> int:
    """A babbler's ID: any 11-bit number, or a message of the DBC by name."""
    t = text.strip()
    if t[:1].isdigit():
        return whole(t, "CAN ID", 0, 0x7FF)
    spec = codec.specs.get(t.upper())
    if spec is None:
        raise FaultSpecError(f"{text!r} is neither a CAN ID nor a message of the DBC "
                             f"({', '.join(sorted(codec.specs))})")
    return spec.frame_id


def parse_wire_fault(text: str, kind: str, args: list[str], window_text: str | None, codec: Codec) -> WireFault:
    """One wire fault (`kind` in WIRE_KINDS) from its specification's parts, split as parse_fault splits them."""
    window = _window(window_text)

    def need(n_min: int, n_max: int) -> None:
        if not n_min <= len(args) <= n_max:
            raise FaultSpecError(f"{text!r}: {WIRE_KINDS[kind]}")

    if kind == "biterr":
        need(1, 3)
        ids = None if args[0].strip().lower() == "any" else ids_of(codec, args[0])
        count = whole(args[2], "count", 1, 1_000_000) if len(args) > 2 else None
        if window.end_ns is None and count is None:
            raise FaultSpecError(f"{text!r}: biterr needs an end, @START-END or a count N (the broker keeps a "
                                 "fault after hil inject ends)")
        return BitErrors(window, ids=ids, rate=fraction(args[1]) if len(args) > 1 else 1.0, count=count)
    if kind == "busoff":
        need(1, 1)
        if window.end_ns is not None:
            raise FaultSpecError(f"{text!r}: bus-off is an instant (the node restarts by itself): give @T, not a "
                                 "window")
        if not _NODE.match(args[0].strip()):
            raise FaultSpecError(f"{args[0]!r} is not a node name (1-32 letters, digits, '-', '_', '.')")
        return BusOff(window, node=args[0].strip())
    if kind == "stuck":
        need(0, 1)
        span = None if window.end_ns is None else window.end_ns - window.start_ns
        duration = parse_time_ns(args[0], "ms") if args else span
        if duration is None or duration <= 0:
            raise FaultSpecError(f"{text!r}: how long? stuck:MS@START or stuck@START-END")
        if args and span is not None and span != duration:
            raise FaultSpecError(f"{text!r}: give the duration once (stuck:MS@START or stuck@START-END)")
        if duration > STUCK_MAX_NS:
            raise FaultSpecError(f"{text!r}: stuck for at most {STUCK_MAX_NS / 1e9:g} s")
        return StuckDominant(Window(window.start_ns, window.start_ns + duration), duration_ns=duration)
    if kind == "saturate":
        need(1, 2)
        if window.end_ns is None:
            raise FaultSpecError(f"{text!r}: saturate needs its window's end, @START-END (the broker keeps a "
                                 "babbler after hil inject ends)")
        dlc = whole(args[1], "DLC", 0, 8) if len(args) > 1 else 8
        return Saturate(window, can_id=_can_id(codec, args[0]), dlc=dlc)
    raise FaultSpecError(f"unknown wire fault kind {kind!r}")  # pragma: no cover
