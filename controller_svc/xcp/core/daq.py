"""Dynamic DAQ of the XCP slave: lists, ODTs and entries the master allocates, sampled at one event per cycle.

One event channel (0, ``cycle_10ms``): the end of the controller cycle, after the cycle's frames are out.
Each running list sends one DTO per ODT every ``prescaler`` events: ``[PID = absolute ODT number]
[timestamp, 4 bytes, first ODT only, if the list asked for it] [entries]``. All lists of an event are read
from one snapshot of the memory (event consistency).

A list is only started (or selected) while the bus stays within its budget: the contract's cyclic frames plus
every running and selected list, each DTO costed at its worst-case length with bit stuffing (55 + 10·n bits
for an 11-bit ID and n data bytes, docs/design.md §3), must stay at or below ``budget_pct`` of the bit
rate; beyond it the start or select is refused with ERR_DAQ_CONFIG and nothing changes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from controller_svc.xcp.core.protocol import MAX_DAQ_PID, MAX_DTO, TIME_UNIT_NS, Err, err, res

MODE_SELECTED = 0x01
MODE_DIRECTION_STIM = 0x02
MODE_DTO_CTR = 0x08
MODE_TIMESTAMP = 0x10
MODE_PID_OFF = 0x20
MODE_RUNNING = 0x40
MODE_RESUME = 0x80


def frame_bits_worst_case(n_bytes: int) -> int:
    """Bits one classic CAN frame with an 11-bit ID occupies, worst-case stuffing and interframe space."""
    return 55 + 10 * n_bytes


@dataclass(frozen=True, kw_only=True, slots=True)
class DaqConfig:
    max_daq: int = 16                 # DAQ lists the master may allocate
    max_odt_total: int = 64           # ODTs over all lists (<= 252: one PID each)
    max_entries_total: int = 256      # ODT entries over all lists
    max_entry_size: int = MAX_DTO - 1
    timestamp_size: int = 4           # bytes
    timestamp_unit: int = 4           # TIME_UNIT_NS key: 10 us
    timestamp_ticks: int = 1
    event_cycle_ns: int = 10_000_000
    event_time_cycle: int = 10        # GET_DAQ_EVENT_INFO: 10 x 1 ms
    event_time_unit: int = 6
    bitrate_bps: int = 500_000
    contract_bits_per_s: float = 0.0  # the contract's cyclic frames on the same bus
    budget_pct: float = 60.0

    def __post_init__(self):
        if not 1 <= self.max_odt_total <= MAX_DAQ_PID + 1:
            raise ValueError(f"max_odt_total {self.max_odt_total} not in [1, {MAX_DAQ_PID + 1}]")
        if not 0.0 < self.budget_pct <= 100.0:
            raise ValueError(f"budget_pct {self.budget_pct} not in (0, 100]")
        if self.timestamp_size not in (1, 2, 4) or self.timestamp_unit not in TIME_UNIT_NS:
            raise ValueError("timestamp_size must be 1, 2 or 4 bytes and timestamp_unit an XCP time unit")
        if self.event_cycle_ns <= 0 or self.bitrate_bps <= 0:
            raise ValueError("event_cycle_ns and bitrate_bps must be positive")


@dataclass(slots=True)
class OdtEntry:
    address: int = 0
    size: int = 0       # 0: not written yet


@dataclass(slots=True)
class Odt:
    entries: list[OdtEntry]

    def payload_bytes(self) -> int:
        return sum(e.size for e in self.entries)


@dataclass(slots=True)
class DaqList:
    odts: list[Odt] | None = None
    mode: int = 0             # MODE_TIMESTAMP is the only settable bit
    event: int | None = None
    prescaler: int = 1
    priority: int = 0
    selected: bool = False
    running: bool = False
    first_pid: int = 0
    counter: int = 0

    def dto_lengths(self, ts_size: int) -> list[int]:
        ts = ts_size if self.mode & MODE_TIMESTAMP else 0
        return [1 + (ts if k == 0 else 0) + odt.payload_bytes() for k, odt in enumerate(self.odts or [])]


class DaqProcessor:
    """The DAQ half of the slave. Every method returns a response packet; none raises on bad input."""

    def __init__(self, config: DaqConfig, readable: Callable[[int, int], bool]):
        self.config = config
        self.readable = readable     # may the DAQ read [address, address + n)?
        self.lists: list[DaqList] = []
        self._state = "free"         # free -> daq -> odt -> entry (dynamic allocation sequence)
        self._ptr: tuple[int, int, int] | None = None
        self.refused_over_budget = 0

    # --- state ---------------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return any(d.running for d in self.lists)

    def stop_all(self) -> None:
        for d in self.lists:
            d.running = d.selected = False

    def reset(self) -> None:
        self.lists = []
        self._state = "free"
        self._ptr = None

    def _odt_total(self) -> int:
        return sum(len(d.odts or ()) for d in self.lists)

    def _entry_total(self) -> int:
        return sum(len(o.entries) for d in self.lists for o in (d.odts or ()))

    def _list(self, number: int) -> DaqList | None:
        return self.lists[number] if 0 <= number < len(self.lists) else None

    # --- budget --------------------------------------------------------------------------------------
    def bits_per_s(self, lists: list[DaqList]) -> float:
        events_per_s = 1e9 / self.config.event_cycle_ns
        total = 0.0
        for d in lists:
            bits = sum(frame_bits_worst_case(n) for n in d.dto_lengths(self.config.timestamp_size))
            total += bits * events_per_s / max(d.prescaler, 1)
        return total

    def load_pct(self, lists: list[DaqList]) -> float:
        return 100.0 * (self.config.contract_bits_per_s + self.bits_per_s(lists)) / self.config.bitrate_bps

    def _within_budget(self, extra: DaqList | None = None) -> bool:
        active = [d for d in self.lists if d.running or d.selected]
        if extra is not None and extra not in active:
            active.append(extra)
        return self.load_pct(active) <= self.config.budget_pct + 1e-9

    # --- commands ------------------------------------------------------------------------------------
    def processor_info(self) -> bytes:
        props = 0x01 | 0x02 | 0x10        # DYNAMIC, PRESCALER_SUPPORTED, TIMESTAMP_SUPPORTED
        key_byte = 0x00                   # IDF_ABS_ODT_NUMBER, address extension free, default optimisation
        c = self.config
        return res(props, c.max_daq & 0xFF, c.max_daq >> 8, 1, 0, 0, key_byte)

    def resolution_info(self) -> bytes:
        c = self.config
        ts_mode = (c.timestamp_unit << 4) | c.timestamp_size      # not fixed: the list chooses
        return res(1, c.max_entry_size, 1, 0, ts_mode, c.timestamp_ticks & 0xFF, c.timestamp_ticks >> 8)

    def event_info(self, event: int, name_length: int) -> bytes:
        if event != 0:
            return err(Err.OUT_OF_RANGE)
        props = 0x04 | (0x02 << 6)        # DAQ, consistency EVENT
        c = self.config
        return res(props, 0xFF, name_length, c.event_time_cycle, c.event_time_unit, 0)

    def free(self) -> bytes:
        self.stop_all()
        self.reset()
        return res()

    def clear_list(self, daq: int) -> bytes:
        """CLEAR_DAQ_LIST: the list stops and its entries are emptied; its allocation (ODTs, entry counts) stays."""
        d = self._list(daq)
        if d is None:
            return err(Err.OUT_OF_RANGE)
        d.running = d.selected = False
        d.mode, d.event, d.prescaler, d.priority, d.counter = 0, None, 1, 0, 0
        for odt in d.odts or ():
            odt.entries = [OdtEntry() for _ in odt.entries]
        return res()

    def alloc_daq(self, count: int) -> bytes:
        if self.running:
            return err(Err.DAQ_ACTIVE)
        if self._state != "free":
            return err(Err.SEQUENCE)
        if count > self.config.max_daq:
            return err(Err.MEMORY_OVERFLOW)
        self.lists = [DaqList() for _ in range(count)]
        self._state = "daq"
        return res()

    def alloc_odt(self, daq: int, count: int) -> bytes:
        if self.running:
            return err(Err.DAQ_ACTIVE)
        if self._state not in ("daq", "odt"):
            return err(Err.SEQUENCE)
        d = self._list(daq)
        if d is None:
            return err(Err.OUT_OF_RANGE)
        if d.odts is not None:
            return err(Err.SEQUENCE)
        if self._odt_total() + count > self.config.max_odt_total:
            return err(Err.MEMORY_OVERFLOW)
        d.odts = [Odt(entries=[]) for _ in range(count)]
        pid = 0
        for lst in self.lists:
            lst.first_pid = pid
            pid += len(lst.odts or ())
        self._state = "odt"
        return res()

    def alloc_odt_entry(self, daq: int, odt: int, count: int) -> bytes:
        if self.running:
            return err(Err.DAQ_ACTIVE)
        if self._state not in ("odt", "entry"):
            return err(Err.SEQUENCE)
        d = self._list(daq)
        if d is None or d.odts is None or not 0 <= odt < len(d.odts):
            return err(Err.OUT_OF_RANGE)
        if d.odts[odt].entries:
            return err(Err.SEQUENCE)
        if self._entry_total() + count > self.config.max_entries_total:
            return err(Err.MEMORY_OVERFLOW)
        d.odts[odt].entries = [OdtEntry() for _ in range(count)]
        self._state = "entry"
        return res()

    def set_ptr(self, daq: int, odt: int, entry: int) -> bytes:
        d = self._list(daq)
        if d is None or d.odts is None or not 0 <= odt < len(d.odts) or not 0 <= entry < len(d.odts[odt].entries):
            self._ptr = None
            return err(Err.OUT_OF_RANGE)
        if d.running:
            return err(Err.DAQ_ACTIVE)
        self._ptr = (daq, odt, entry)
        return res()

    def write(self, bit_offset: int, size: int, ext: int, address: int) -> bytes:
        if self._ptr is None:
            return err(Err.SEQUENCE)
        daq, odt_n, entry_n = self._ptr
        d = self.lists[daq]
        if d.running:
            return err(Err.DAQ_ACTIVE)
        odt = d.odts[odt_n]
        if entry_n >= len(odt.entries):
            return err(Err.OUT_OF_RANGE)
        if bit_offset != 0xFF or not 1 <= size <= self.config.max_entry_size or ext != 0:
            return err(Err.OUT_OF_RANGE)
        if not self.readable(address, size):
            return err(Err.ACCESS_DENIED)
        old = odt.entries[entry_n].size
        if 1 + odt.payload_bytes() - old + size > MAX_DTO:
            return err(Err.DAQ_CONFIG)
        odt.entries[entry_n] = OdtEntry(address=address, size=size)
        self._ptr = (daq, odt_n, entry_n + 1)
        return res()

    def set_list_mode(self, mode: int, daq: int, event: int, prescaler: int, priority: int) -> bytes:
        d = self._list(daq)
        if d is None or d.odts is None:
            return err(Err.OUT_OF_RANGE)
        if d.running:
            return err(Err.DAQ_ACTIVE)
        if mode & ~(MODE_TIMESTAMP | MODE_SELECTED) or event != 0 or prescaler < 1:
            return err(Err.OUT_OF_RANGE)
        candidate_mode = mode & MODE_TIMESTAMP
        ts = self.config.timestamp_size if candidate_mode else 0
        if d.odts and 1 + ts + d.odts[0].payload_bytes() > MAX_DTO:
            return err(Err.DAQ_CONFIG)
        d.mode, d.event, d.prescaler, d.priority = candidate_mode, event, prescaler, priority
        return res()

    def get_list_mode(self, daq: int) -> bytes:
        d = self._list(daq)
        if d is None:
            return err(Err.OUT_OF_RANGE)
        mode = d.mode | (MODE_SELECTED if d.selected else 0) | (MODE_RUNNING if d.running else 0)
        event = d.event if d.event is not None else 0
        return res(mode, 0, 0, event & 0xFF, event >> 8, d.prescaler, d.priority)

    def _startable(self, d: DaqList) -> bool:
        # An ODT may have no entries (a master leaves the first one empty when the timestamp fills it), but every
        # allocated entry must have been written.
        return bool(d.odts) and d.event is not None and all(e.size for o in d.odts for e in o.entries)

    def start_stop_list(self, mode: int, daq: int) -> bytes:
        d = self._list(daq)
        if d is None:
            return err(Err.OUT_OF_RANGE)
        if mode == 0:
            d.running = d.selected = False
            return res(d.first_pid)
        if mode not in (1, 2):
            return err(Err.MODE_NOT_VALID)
        if not self._startable(d):
            return err(Err.DAQ_CONFIG)
        if not d.running and not self._within_budget(d):
            self.refused_over_budget += 1
            return err(Err.DAQ_CONFIG)
        if mode == 1:
            if not d.running:
                d.counter = 0
            d.running, d.selected = True, False
        else:
            d.selected = True
        return res(d.first_pid)

    def start_stop_synch(self, mode: int) -> bytes:
        if mode == 0:
            self.stop_all()
        elif mode == 1:
            for d in self.lists:
                if d.selected:
                    if not d.running:
                        d.counter = 0
                    d.running, d.selected = True, False
        elif mode == 2:
            for d in self.lists:
                if d.selected:
                    d.running = d.selected = False
        else:
            return err(Err.MODE_NOT_VALID)
        return res()

    # --- sampling ------------------------------------------------------------------------------------
    def timestamp(self, t_ns: int) -> int:
        c = self.config
        return (t_ns // (TIME_UNIT_NS[c.timestamp_unit] * c.timestamp_ticks)) & ((1 << (8 * c.timestamp_size)) - 1)

    def on_event(self, event: int, t_ns: int, read: Callable[[int, int], bytes]) -> list[bytes]:
        """The DTOs of every running list on ``event`` at time ``t_ns`` (its prescaler permitting)."""
        out: list[bytes] = []
        ts_bytes: bytes | None = None
        for d in self.lists:
            if not d.running or d.event != event:
                continue
            due = d.counter % d.prescaler == 0
            d.counter += 1
            if not due:
                continue
            for k, odt in enumerate(d.odts or ()):
                dto = bytearray((d.first_pid + k,))
                if k == 0 and d.mode & MODE_TIMESTAMP:
                    if ts_bytes is None:
                        ts_bytes = self.timestamp(t_ns).to_bytes(self.config.timestamp_size, "little")
                    dto += ts_bytes
                for e in odt.entries:
                    dto += read(e.address, e.size)
                out.append(bytes(dto))
        return out
