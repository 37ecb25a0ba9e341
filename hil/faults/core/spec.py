"""The fault specifications' shared grammar (pure): times, windows, message and ID targets, fractions, rates,
whole numbers; and the error every refused specification raises. Used by `injector` (faults on frames) and
`wirefaults` (faults on the wire of a timed bus)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from hil.core.codec import Codec, MessageSpec

CYCLE_NS = 10_000_000


class FaultSpecError(ValueError):
    """A fault specification that cannot be carried out; the message says why."""


@dataclass(frozen=True, slots=True)
class Window:
    start_ns: int = 0
    end_ns: int | None = None    # None: until the end

    def __post_init__(self):
        if self.start_ns < 0 or (self.end_ns is not None and self.end_ns <= self.start_ns):
            raise FaultSpecError(f"fault window [{self.start_ns / 1e9:g} s, {(self.end_ns or 0) / 1e9:g} s) is empty "
                                 "or negative")

    def contains(self, t_ns: int) -> bool:
        return self.start_ns <= t_ns and (self.end_ns is None or t_ns < self.end_ns)

    def describe(self) -> str:
        end = "end" if self.end_ns is None else f"{self.end_ns / 1e9:g} s"
        return f"[{self.start_ns / 1e9:g} s, {end})"


_TIME = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*(ms|s|c)?\s*$")


def parse_time_ns(text: str, default_unit: str = "s") -> int:
    m = _TIME.match(text)
    if not m:
        raise FaultSpecError(f"{text!r} is not a time (e.g. 2s, 1500ms, 100c)")
    value, unit = float(m.group(1)), m.group(2) or default_unit
    if not math.isfinite(value) or value > 1e6:
        raise FaultSpecError(f"{text!r} is not a time (e.g. 2s, 1500ms, 100c)")
    return round(value * {"s": 1e9, "ms": 1e6, "c": CYCLE_NS}[unit])


def parse_window(text: str) -> Window:
    start, sep, end = text.partition("-")
    if not sep:
        raise FaultSpecError(f"window {text!r} wants START-END, e.g. 2s-4s")
    return Window(parse_time_ns(start), parse_time_ns(end) if end.strip() else None)


def message(codec: Codec, text: str) -> MessageSpec:
    t = text.strip()
    try:
        frame_id = int(t, 0)
    except ValueError:
        frame_id = None
    if frame_id is not None:
        if frame_id not in codec.by_id:
            raise FaultSpecError(f"0x{frame_id:03X} is not a message of the DBC")
        return codec.by_id[frame_id]
    try:
        return codec.specs[t.upper()]
    except KeyError:
        raise FaultSpecError(f"{text!r} is neither a CAN ID nor a message of the DBC "
                             f"({', '.join(sorted(codec.specs))})") from None


def ids_of(codec: Codec, target: str) -> frozenset[int]:
    t = target.strip().lower()
    if t in ("sensors", "plant"):
        return frozenset(s.frame_id for s in codec.sent_by("PLANT"))
    if t in ("commands", "controller"):
        return frozenset(s.frame_id for s in codec.sent_by("CONTROLLER"))
    if t == "all":
        return frozenset(s.frame_id for s in codec.specs.values() if s.protected)
    return frozenset({message(codec, target).frame_id})


def fraction(text: str) -> float:
    t = text.strip()
    try:
        value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise FaultSpecError(f"{text!r} is not a fraction (50% or 0.5)") from None
    if not 0.0 < value <= 1.0:
        raise FaultSpecError(f"{text!r} is not in (0, 100] %")
    return value


def rate(text: str) -> float:
    t = text.strip().lower().removesuffix("hz")
    try:
        value = float(t)
    except ValueError:
        raise FaultSpecError(f"{text!r} is not a rate in Hz (e.g. 1000hz)") from None
    if not math.isfinite(value) or not 0 < value <= 100_000:
        raise FaultSpecError(f"{text!r} is not a rate in (0, 100000] Hz")
    return value


def whole(text: str, what: str, lo: int, hi: int) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise FaultSpecError(f"{what} {text!r} is not a whole number") from None
    if not lo <= value <= hi:
        raise FaultSpecError(f"{what} {value} not in [{lo}, {hi}]")
    return value
