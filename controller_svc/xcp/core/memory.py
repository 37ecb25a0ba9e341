"""The XCP memory map: calibration parameters, measurement signals and identification strings at fixed addresses.

Generated from the parameter store's stable indices and the measurement table, and shared by the slave and the
A2L generator, so the two cannot disagree. Byte order Intel, address granularity BYTE, address extension 0.

| segment | base        | contents                                                                   |
| ------- | ----------- | -------------------------------------------------------------------------- |
| CAL     | 0x0001_0000 | parameter ``index`` at base + 4·index: float32 or int32 as the store says;  |
|         |             | two pages (0 working/RAM, 1 reference/FLASH)                              |
| MEAS    | 0x0002_0000 | measurement signal ``i`` at base + 4·i (float32, uint32 or int32), read-only |
| ID      | 0x0003_0000 | EPK (the A2L's ADDR_EPK), GET_ID strings, the event channel's name; read-only |
| A2L     | 0x0010_0000 | the A2L file GET_ID type 4 offers, for UPLOAD only (not a MEMORY_SEGMENT)   |

The EPK is a digest of everything that decides how a tool reads the map (names, types, addresses, limits,
units), so an A2L from another build of the parameter set is detected by its EPK.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from controller_svc.xcp.core.protocol import GetIdType
from controller_svc.xcp.core.signals import SIGNAL_STRUCT_CODES, SIGNALS, SignalSpec

CAL_BASE = 0x0001_0000
MEAS_BASE = 0x0002_0000
ID_BASE = 0x0003_0000
A2L_FILE_BASE = 0x0010_0000
SLOT_BYTES = 4
ID_SLOT_BYTES = 64
EVENT_NAME = "cycle_10ms"
EVENT_SHORT_NAME = "cyc10ms"
A2L_NAME = "hil4ws_controller"
ASCII_ID = "hil4ws controller_svc XCP on CAN"
MAP_VERSION = 1


class ParamSpecLike(Protocol):
    """What the map needs of a parameter (``controller_svc.params.store.ParameterSpec`` fits)."""

    index: int
    name: str
    block: str
    type: str
    unit: str
    default: float | int
    min: float
    max: float
    step: float
    description: str


@dataclass(frozen=True, kw_only=True, slots=True)
class CalEntry:
    index: int
    name: str
    block: str
    type: str          # "f32" or "i32"
    address: int
    unit: str
    lower: float
    upper: float
    step: float
    default: float | int
    description: str


@dataclass(frozen=True, kw_only=True, slots=True)
class MeasEntry:
    index: int
    name: str
    group: str
    type: str          # "f32", "u32" or "i32"
    address: int
    unit: str
    lower: float
    upper: float
    description: str


@dataclass(frozen=True, kw_only=True, slots=True)
class Segment:
    name: str
    kind: str          # "cal", "meas" or "id"
    base: int
    size: int

    def contains(self, address: int, n: int) -> bool:
        return self.base <= address and address + n <= self.base + self.size


def f32_shortest(value: float) -> float:
    """The shortest decimal that is the same float32 as ``value`` (what a tool showed the user): a float32
    written over XCP lands in the store as the number typed, not as its binary expansion (0.15, not 0.15000000596)."""
    if not math.isfinite(value):
        return value
    want = struct.pack("<f", value)
    for digits in range(1, 10):
        candidate = float(f"{value:.{digits}g}")
        try:
            if struct.pack("<f", candidate) == want:
                return candidate
        except OverflowError:
            continue
    return value


def pack_f32(value: float) -> bytes:
    try:
        return struct.pack("<f", value)
    except OverflowError:   # beyond float32: what a float32 would hold
        return struct.pack("<f", math.copysign(math.inf, value))


class MemoryMap:
    """Addresses and encodings of everything the slave serves; pure data plus packing helpers."""

    def __init__(self, specs: Sequence[ParamSpecLike], signals: Sequence[SignalSpec] = SIGNALS):
        cal = []
        for pos, s in enumerate(specs):
            if s.index != pos:
                raise ValueError(f"parameter {s.name!r} has index {s.index}, expected {pos}: indices must be dense")
            if s.type not in ("float", "int"):
                raise ValueError(f"parameter {s.name!r} has type {s.type!r}; the map knows float and int")
            cal.append(CalEntry(index=s.index, name=s.name, block=s.block, type="f32" if s.type == "float" else "i32",
                                address=CAL_BASE + SLOT_BYTES * s.index, unit=s.unit, lower=float(s.min),
                                upper=float(s.max), step=float(s.step), default=s.default,
                                description=s.description))
        meas = [MeasEntry(index=i, name=g.name, group=g.group, type=g.type, address=MEAS_BASE + SLOT_BYTES * i,
                          unit=g.unit, lower=float(g.lower), upper=float(g.upper), description=g.description)
                for i, g in enumerate(signals)]
        names = [e.name for e in cal] + [e.name for e in meas]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"names used twice in the XCP memory map: {dup}")
        self.cal: tuple[CalEntry, ...] = tuple(cal)
        self.meas: tuple[MeasEntry, ...] = tuple(meas)
        self.signals: tuple[SignalSpec, ...] = tuple(signals)
        self.cal_by_name = {e.name: e for e in cal}
        self._cal_struct = struct.Struct("<" + "".join("f" if e.type == "f32" else "i" for e in cal))
        self._meas_struct = struct.Struct("<" + "".join(SIGNAL_STRUCT_CODES[g.type] for g in signals))
        self.epk = f"hil4ws-ctrl-{MAP_VERSION}-{self._digest()}"
        id_strings = [(GetIdType.EPK, self.epk), (GetIdType.ASCII_TEXT, ASCII_ID),
                      (GetIdType.ASAM_MC2_NAME, A2L_NAME), (None, EVENT_NAME)]
        self.id_addresses: dict[GetIdType | None, tuple[int, bytes]] = {}
        id_image = bytearray()
        for key, text in id_strings:
            raw = text.encode("ascii")
            if len(raw) >= ID_SLOT_BYTES:
                raise ValueError(f"identification string {text!r} is too long")
            self.id_addresses[key] = (ID_BASE + len(id_image), raw)
            id_image += raw.ljust(ID_SLOT_BYTES, b"\0")
        self.id_image = bytes(id_image)
        self.epk_address = self.id_addresses[GetIdType.EPK][0]
        self.event_name_address = self.id_addresses[None][0]
        self.segments = (
            Segment(name="CAL", kind="cal", base=CAL_BASE, size=SLOT_BYTES * len(cal)),
            Segment(name="MEAS", kind="meas", base=MEAS_BASE, size=SLOT_BYTES * len(meas)),
            Segment(name="ID", kind="id", base=ID_BASE, size=len(self.id_image)),
        )
        self.cal_segment, self.meas_segment, self.id_segment = self.segments

    def _digest(self) -> str:
        h = hashlib.sha256()
        for e in self.cal:
            h.update(f"C|{e.name}|{e.type}|{e.address:x}|{e.lower!r}|{e.upper!r}|{e.unit}\n".encode())
        for e in self.meas:
            h.update(f"M|{e.name}|{e.type}|{e.address:x}|{e.unit}\n".encode())
        return h.hexdigest()[:16]

    # --- lookup ------------------------------------------------------------------------------------
    def segment_of(self, address: int, n: int) -> Segment | None:
        """The segment holding all of [address, address + n), or None."""
        for seg in self.segments:
            if seg.contains(address, n):
                return seg
        return None

    def cal_entries_in(self, address: int, n: int) -> Iterable[CalEntry]:
        first = (address - CAL_BASE) // SLOT_BYTES
        last = (address + n - 1 - CAL_BASE) // SLOT_BYTES
        return self.cal[max(first, 0):last + 1]

    # --- encoding ----------------------------------------------------------------------------------
    def pack_cal(self, values: Mapping[str, float | int]) -> bytes:
        vals = [values[e.name] for e in self.cal]
        try:
            return self._cal_struct.pack(*vals)
        except (OverflowError, struct.error):
            return b"".join(pack_f32(v) if e.type == "f32" else struct.pack("<i", int(v))
                            for e, v in zip(self.cal, vals, strict=True))

    def pack_meas(self, values: Sequence[float | int]) -> bytes:
        try:
            return self._meas_struct.pack(*values)
        except (OverflowError, struct.error):
            return b"".join(pack_f32(v) if g.type == "f32" else struct.pack("<" + SIGNAL_STRUCT_CODES[g.type], v)
                            for g, v in zip(self.signals, values, strict=True))

    def slot_bytes(self, entry: CalEntry, value: float | int) -> bytes:
        return pack_f32(float(value)) if entry.type == "f32" else struct.pack("<i", int(value))

    @staticmethod
    def decode_slot(entry: CalEntry, raw: bytes) -> float | int:
        """The value four bytes at a parameter's address stand for (a float32 as its shortest decimal)."""
        if entry.type == "f32":
            return f32_shortest(struct.unpack("<f", raw)[0])
        return struct.unpack("<i", raw)[0]

    def describe(self) -> dict[str, Any]:
        return {"epk": self.epk, "cal": [(e.name, hex(e.address), e.type) for e in self.cal],
                "meas": [(e.name, hex(e.address), e.type) for e in self.meas]}
