"""Fault transforms on CAN frames: pure (no bus, no clock, no I/O), frame in -> frames out.

Time is an input (`t_ns`, monotonic integer nanoseconds; in lockstep the plant's cycle x 10 ms, in real time the
proxy's clock) and randomness is a seeded numpy Generator, so a fault run is reproducible frame for frame.

Every fault acts inside its window [start_ns, end_ns) on the frames of its target IDs:

=============  ==========================================================================================
kind           what reaches the receiver
=============  ==========================================================================================
drop           each target frame is lost with probability `fraction`
silence        every target frame is lost (a dead sender, a cut wire, or a whole direction)
delay          each target frame is released `delay_ns` later (the edge holds it; order may change)
crc            byte 0 (the Profile 1 CRC) is wrong; everything else intact
freeze         the alive counter repeats the value it had when the window opened; CRC recomputed
skip           the alive counter advances by `step` per frame (a jump every frame); CRC recomputed
dlc            the frame is cut (or zero-padded) to `dlc` bytes
value          one signal carries a raw pattern the sender would never produce (nan = the "signal not
               available" pattern, +inf / -inf = the extremes of the bit field, oor = one step beyond the
               DBC range, or a physical value); counter and CRC recomputed so that only the value is wrong
unknown        extra frames with IDs the DBC does not define, at `rate_hz`
babble         a babbling node: frames of ID 0x000 (top priority) at `rate_hz`
=============  ==========================================================================================

NaN and infinities cannot travel as such: every contract signal is an integer on the wire, and the codec refuses to
encode a non-finite value. What a faulty sender can put on the bus instead is a raw pattern outside the DBC range,
which is what `value` injects; a pattern that still lies inside the range (`in_dbc_range`) is a plausible value the
receiver cannot refuse.

`FaultInjector` chains the faults in order and logs each frame it altered (`Action`), which the campaign compares
with the receiver's reaction.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from hil.core.codec import Codec, MessageSpec
from hil.core.e2e import COUNTER_MODULO, e2e_crc
from hil.faults.core.spec import CYCLE_NS, FaultSpecError, Window, parse_time_ns, parse_window  # noqa: F401
from hil.faults.core.spec import fraction as _fraction
from hil.faults.core.spec import ids_of as _ids_of
from hil.faults.core.spec import message as _message
from hil.faults.core.spec import rate as _rate
from hil.faults.core.spec import whole as _int
from hil.faults.core.wirefaults import WIRE_KINDS, WireFault, parse_wire_fault

BABBLE_ID = 0x000


@dataclass(frozen=True, slots=True)
class Frame:
    can_id: int
    data: bytes
    release_ns: int = 0          # the edge sends it no earlier than this (0: at once)
    is_extended: bool = False


@dataclass(frozen=True, slots=True)
class Action:
    """One frame the injector altered (or generated): when, which ID, what it did."""

    t_ns: int
    can_id: int
    kind: str


@dataclass
class Fault:
    """Base: a kind, a window and the target IDs. Subclasses override `transform` and/or `generate`."""

    kind = "fault"
    window: Window = field(default_factory=Window)
    ids: frozenset[int] = frozenset()

    def active(self, t_ns: int) -> bool:
        return self.window.contains(t_ns)

    def targets(self, can_id: int) -> bool:
        return can_id in self.ids

    def transform(self, frame: Frame, t_ns: int, rng: np.random.Generator) -> list[Frame] | None:
        """Frames that replace `frame` (an active window and a target ID are checked by the caller), or None
        when this fault leaves it as it is."""
        return None

    def generate(self, t_ns: int, rng: np.random.Generator) -> list[Frame]:
        """Frames this fault adds by itself up to `t_ns` (babble, unknown IDs)."""
        return []

    def leave_window(self) -> None:
        """Called once the window has passed (per-window state, e.g. a frozen counter, is reset)."""


@dataclass
class Drop(Fault):
    kind = "drop"
    fraction: float = 1.0

    def __post_init__(self):
        if not 0.0 < self.fraction <= 1.0:
            raise FaultSpecError(f"drop fraction {self.fraction} not in (0, 1]")

    def transform(self, frame, t_ns, rng):
        return [] if self.fraction >= 1.0 or rng.random() < self.fraction else None


@dataclass
class Silence(Fault):
    kind = "silence"

    def transform(self, frame, t_ns, rng):
        return []


@dataclass
class Delay(Fault):
    kind = "delay"
    delay_ns: int = 0

    def __post_init__(self):
        if not 0 < self.delay_ns <= 10_000_000_000:
            raise FaultSpecError(f"delay {self.delay_ns / 1e6:g} ms not in (0, 10000] ms")

    def transform(self, frame, t_ns, rng):
        return [Frame(frame.can_id, frame.data, max(frame.release_ns, t_ns) + self.delay_ns, frame.is_extended)]


@dataclass
class CorruptCrc(Fault):
    kind = "crc"

    def transform(self, frame, t_ns, rng):
        if not frame.data:
            return None
        data = bytearray(frame.data)
        data[0] ^= 0xFF
        return [Frame(frame.can_id, bytes(data), frame.release_ns, frame.is_extended)]


class _CounterField:
    """Where a protected message keeps its alive counter, and how to rewrite it with a valid CRC."""

    def __init__(self, codec: Codec, spec: MessageSpec):
        layout = codec.layouts.get(spec.name)
        if not spec.protected or layout is None:
            raise FaultSpecError(f"{spec.name} (0x{spec.frame_id:03X}) has no alive counter")
        fields = {name: (start, length) for name, start, length, _, _ in layout.fields}
        self.start, self.length = fields[spec.counter_signal]
        self.spec = spec

    def read(self, data: bytes) -> int:
        return (int.from_bytes(data, "little") >> self.start) & ((1 << self.length) - 1)

    def write(self, data: bytes, counter: int) -> bytes:
        word = int.from_bytes(data, "little")
        mask = ((1 << self.length) - 1) << self.start
        word = (word & ~mask) | ((counter << self.start) & mask)
        out = bytearray(word.to_bytes(len(data), "little"))
        out[0] = e2e_crc(self.spec.data_id, out[1:])
        return bytes(out)


@dataclass
class FreezeCounter(Fault):
    kind = "freeze"
    fields: dict = field(default_factory=dict)   # can_id -> _CounterField
    _frozen: dict = field(default_factory=dict)

    def transform(self, frame, t_ns, rng):
        f = self.fields[frame.can_id]
        if len(frame.data) != f.spec.length:
            return None
        value = self._frozen.setdefault(frame.can_id, f.read(frame.data))
        if value == f.read(frame.data):
            return None   # the window's first frame carries its own counter: not altered yet
        return [Frame(frame.can_id, f.write(frame.data, value), frame.release_ns, frame.is_extended)]

    def leave_window(self):
        self._frozen.clear()


@dataclass
class SkipCounter(Fault):
    kind = "skip"
    step: int = 2
    fields: dict = field(default_factory=dict)
    _offset: dict = field(default_factory=dict)

    def __post_init__(self):
        if not 2 <= self.step < COUNTER_MODULO:
            raise FaultSpecError(f"counter step {self.step} not in [2, {COUNTER_MODULO - 1}]")

    def transform(self, frame, t_ns, rng):
        f = self.fields[frame.can_id]
        if len(frame.data) != f.spec.length:
            return None
        # The offset grows by step - 1 per frame, so consecutive frames differ by `step`; after the window it
        # stays, and the counter runs on by one per frame again.
        offset = (self._offset.get(frame.can_id, 0) + self.step - 1) % COUNTER_MODULO
        self._offset[frame.can_id] = offset
        value = (f.read(frame.data) + offset) % COUNTER_MODULO
        return [Frame(frame.can_id, f.write(frame.data, value), frame.release_ns, frame.is_extended)]

    def apply_offset(self, frame: Frame) -> Frame:
        """Outside the window: keep the accumulated offset (a real sender that skipped stays skipped)."""
        offset = self._offset.get(frame.can_id, 0)
        f = self.fields.get(frame.can_id)
        if not offset or f is None or len(frame.data) != f.spec.length:
            return frame
        value = (f.read(frame.data) + offset) % COUNTER_MODULO
        return Frame(frame.can_id, f.write(frame.data, value), frame.release_ns, frame.is_extended)


@dataclass
class WrongDlc(Fault):
    kind = "dlc"
    dlc: int = 7

    def __post_init__(self):
        if not 0 <= self.dlc <= 8:
            raise FaultSpecError(f"DLC {self.dlc} not in [0, 8]")

    def transform(self, frame, t_ns, rng):
        if len(frame.data) == self.dlc:
            return None
        data = frame.data[:self.dlc].ljust(self.dlc, b"\0")
        return [Frame(frame.can_id, data, frame.release_ns, frame.is_extended)]


VALUE_KINDS = ("nan", "inf", "-inf", "oor")


@dataclass
class BadValue(Fault):
    kind = "value"
    message: str = ""
    signal: str = ""
    what: str = "nan"
    raw: int = 0                 # the raw pattern written into the signal's bit field
    in_dbc_range: bool = False   # True: a plausible value the receiver cannot refuse
    start: int = 0
    length: int = 0
    counter: _CounterField | None = None
    data_id: int = 0

    def transform(self, frame, t_ns, rng):
        if len(frame.data) != self.counter.spec.length:
            return None
        word = int.from_bytes(frame.data, "little")
        mask = ((1 << self.length) - 1) << self.start
        word = (word & ~mask) | (((self.raw & ((1 << self.length) - 1)) << self.start) & mask)
        out = bytearray(word.to_bytes(len(frame.data), "little"))
        out[0] = e2e_crc(self.data_id, out[1:])   # only the value is wrong
        return [Frame(frame.can_id, bytes(out), frame.release_ns, frame.is_extended)]


@dataclass
class _Generator(Fault):
    rate_hz: float = 1000.0
    _next_ns: int | None = None
    _index: int = 0

    def __post_init__(self):
        if not 0.0 < self.rate_hz <= 100_000.0:
            raise FaultSpecError(f"rate {self.rate_hz:g} Hz not in (0, 100000]")

    def _ids(self) -> Sequence[int]:
        raise NotImplementedError

    def generate(self, t_ns, rng):
        if not self.active(t_ns):
            return []
        period = round(1e9 / self.rate_hz)
        if self._next_ns is None:
            self._next_ns = max(self.window.start_ns, t_ns)
        out = []
        ids = self._ids()
        while self._next_ns <= t_ns and len(out) < 10_000:
            can_id = ids[self._index % len(ids)]
            self._index += 1
            out.append(Frame(can_id, rng.integers(0, 256, 8, dtype=np.uint8).tobytes()))
            self._next_ns += period
        if self._next_ns <= t_ns:   # a long gap between calls: do not catch up forever
            self._next_ns = t_ns + period
        return out

    def leave_window(self):
        self._next_ns = None


@dataclass
class UnknownIds(_Generator):
    kind = "unknown"
    unknown: tuple[int, ...] = (0x555,)

    def _ids(self):
        return self.unknown


@dataclass
class Babble(_Generator):
    kind = "babble"

    def _ids(self):
        return (BABBLE_ID,)


class FaultInjector:
    """The faults of one edge, applied in order to each frame; `log` holds what was altered."""

    def __init__(self, faults: Iterable[Fault], seed: int = 0):
        self.faults = list(faults)
        self.rng = np.random.default_rng(seed)
        self.log: list[Action] = []
        self._was_active = [False] * len(self.faults)

    def _update_windows(self, t_ns: int) -> None:
        for i, fault in enumerate(self.faults):
            active = fault.active(t_ns)
            if self._was_active[i] and not active:
                fault.leave_window()
            self._was_active[i] = active

    def process(self, frame: Frame, t_ns: int) -> list[Frame]:
        """The frames that leave the edge for `frame`, received at `t_ns`."""
        self._update_windows(t_ns)
        frames = [frame]
        for fault in self.faults:
            out: list[Frame] = []
            for f in frames:
                if not fault.active(t_ns) or not fault.targets(f.can_id):
                    if isinstance(fault, SkipCounter) and fault.targets(f.can_id):
                        f = fault.apply_offset(f)
                    out.append(f)
                    continue
                result = fault.transform(f, t_ns, self.rng)
                if result is None:
                    out.append(f)
                else:
                    self.log.append(Action(t_ns, f.can_id, fault.kind))
                    out.extend(result)
            frames = out
        return frames

    def tick(self, t_ns: int) -> list[Frame]:
        """Frames the faults generate by themselves up to `t_ns` (babble, unknown IDs)."""
        self._update_windows(t_ns)
        out = []
        for fault in self.faults:
            generated = fault.generate(t_ns, self.rng)
            if generated:
                self.log.extend(Action(t_ns, f.can_id, fault.kind) for f in generated)
                out.extend(generated)
        return out

    @property
    def generates(self) -> bool:
        return any(isinstance(f, _Generator) for f in self.faults)


# ------------------------------------------------------------------------------------------- specifications
KINDS = {
    "drop": "drop:ID:PCT        lose PCT of ID's frames at random (drop:0x120:50%)",
    "silence": "silence:TARGET      lose every frame of TARGET: an ID, a message, sensors, commands or all",
    "delay": "delay:ID:MS         release ID's frames MS later (delay:VEH_MOTION_1:50ms)",
    "crc": "crc:ID              wrong Profile 1 CRC",
    "freeze": "freeze:ID           the alive counter repeats",
    "skip": "skip:ID[:STEP]      the alive counter advances by STEP (default 2) per frame",
    "dlc": "dlc:ID[:N]          the frame cut (or padded) to N bytes (default 7)",
    "value": "value:MSG.SIGNAL:V   V = nan, inf, -inf, oor (one step past the DBC range) or a physical value",
    "unknown": "unknown:ID[,ID..][:HZ]  frames with IDs the DBC does not define, at HZ (default 100)",
    "babble": "babble[:HZ]         a babbling node at ID 0x000, top priority, at HZ (default 2000)",
}
SPEC_HELP = ("A fault is KIND:ARGS[@WINDOW]. WINDOW is START-END (END may be left out), in s (default), ms or c "
             "(10 ms cycles): @2s-4s, @1500ms-2s, @100c-150c, @3s-. Without a window the fault lasts the whole run. "
             "A bus fault (biterr, busoff, stuck, saturate) acts on the wire of a timed local bus, through its "
             "broker: it names its end (a window's END, a duration or a count; bus-off is an instant, @T).")

def _bad_value(codec: Codec, target: str, what: str, window: Window) -> BadValue:
    name, dot, signal = target.partition(".")
    if not dot:
        raise FaultSpecError(f"value wants MESSAGE.SIGNAL, got {target!r}")
    spec = _message(codec, name)
    try:
        sig = spec.signal(signal)
    except KeyError:
        raise FaultSpecError(f"{spec.name} has no signal {signal!r} "
                             f"({', '.join(s.name for s in spec.signals)})") from None
    layout = codec.layouts.get(spec.name)
    if layout is None:
        raise FaultSpecError(f"{spec.name} cannot be rewritten (no integer layout)")
    _, start, length, _, signed = next(f for f in layout.fields if f[0] == sig.name)
    lo, hi = (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)
    w = what.strip().lower()
    if w == "nan":      # the "signal not available" pattern: all ones unsigned, the most negative raw signed
        raw = lo if signed else hi
    elif w in ("inf", "+inf"):
        raw = hi
    elif w == "-inf":
        raw = lo + 1 if signed else lo
    elif w == "oor":
        raw = sig.raw_max + 1 if sig.raw_max < hi else sig.raw_min - 1
        if not lo <= raw <= hi:
            raise FaultSpecError(f"{spec.name}.{sig.name}: its DBC range fills the bit field; no raw value is out "
                                 "of range")
    else:
        try:
            physical = float(w.removeprefix("="))
        except ValueError:
            raise FaultSpecError(f"value {what!r} is not nan, inf, -inf, oor or a number") from None
        if not math.isfinite(physical):
            raise FaultSpecError(f"value {what!r} is not nan, inf, -inf, oor or a number")
        raw = round((physical - sig.offset) / sig.scale)
        if not lo <= raw <= hi:
            raise FaultSpecError(f"{physical:g} {sig.unit} does not fit the {length}-bit field of "
                                 f"{spec.name}.{sig.name}")
    return BadValue(window=window, ids=frozenset({spec.frame_id}), message=spec.name, signal=sig.name, what=w,
                    raw=raw, in_dbc_range=sig.raw_min <= raw <= sig.raw_max, start=start, length=length,
                    counter=_CounterField(codec, spec) if spec.protected else None, data_id=spec.data_id)


def parse_fault(text: str, codec: Codec) -> Fault | WireFault:
    """One fault from its specification (see KINDS, WIRE_KINDS and SPEC_HELP): a fault on frames, or on the wire
    of a timed bus (hil.faults.core.wirefaults)."""
    body, at, window_text = text.strip().partition("@")
    kind, _, rest = body.partition(":")
    kind = kind.strip().lower()
    args = rest.split(":") if rest else []
    if kind in WIRE_KINDS:
        return parse_wire_fault(text, kind, args, window_text if at else None, codec)
    window = parse_window(window_text) if at else Window()
    if kind not in KINDS:
        raise FaultSpecError(f"unknown fault kind {kind!r}; choose from {', '.join([*KINDS, *WIRE_KINDS])}")

    def need(n_min: int, n_max: int) -> None:
        if not n_min <= len(args) <= n_max:
            raise FaultSpecError(f"{text!r}: {KINDS[kind]}")

    if kind == "babble":
        need(0, 1)
        return Babble(window=window, rate_hz=_rate(args[0]) if args else 2000.0)
    if kind == "unknown":
        need(1, 2)
        ids = []
        for item in args[0].split(","):
            can_id = _int(item.strip(), "CAN ID", 0, 0x7FF)
            if can_id in codec.by_id:
                raise FaultSpecError(f"0x{can_id:03X} is {codec.by_id[can_id].name} in the DBC, not an unknown ID")
            ids.append(can_id)
        return UnknownIds(window=window, unknown=tuple(ids), rate_hz=_rate(args[1]) if len(args) > 1 else 100.0)
    if kind == "value":
        need(2, 2)
        return _bad_value(codec, args[0], args[1], window)
    if kind == "silence":
        need(1, 1)
        return Silence(window=window, ids=_ids_of(codec, args[0]))
    need(1, 2)
    spec = _message(codec, args[0])
    ids = frozenset({spec.frame_id})
    if kind == "drop":
        need(2, 2)
        return Drop(window=window, ids=ids, fraction=_fraction(args[1]))
    if kind == "delay":
        need(2, 2)
        return Delay(window=window, ids=ids, delay_ns=parse_time_ns(args[1], "ms"))
    need(1, 2)
    if kind == "crc":
        need(1, 1)
        if not spec.protected:
            raise FaultSpecError(f"{spec.name} carries no CRC")
        return CorruptCrc(window=window, ids=ids)
    if kind == "freeze":
        need(1, 1)
        return FreezeCounter(window=window, ids=ids, fields={spec.frame_id: _CounterField(codec, spec)})
    if kind == "skip":
        step = _int(args[1], "counter step", 2, COUNTER_MODULO - 1) if len(args) > 1 else 2
        return SkipCounter(window=window, ids=ids, step=step, fields={spec.frame_id: _CounterField(codec, spec)})
    if kind == "dlc":
        dlc = _int(args[1], "DLC", 0, 8) if len(args) > 1 else 7
        if dlc == spec.length:
            raise FaultSpecError(f"DLC {dlc} is {spec.name}'s own length")
        return WrongDlc(window=window, ids=ids, dlc=dlc)
    raise FaultSpecError(f"unknown fault kind {kind!r}")  # pragma: no cover


def sender_of(fault: Fault, codec: Codec) -> str | None:
    """PLANT or CONTROLLER when every target ID is sent by that node; None for generators and mixed targets."""
    senders = {codec.by_id[i].sender for i in fault.ids if i in codec.by_id}
    return senders.pop() if len(senders) == 1 else None
