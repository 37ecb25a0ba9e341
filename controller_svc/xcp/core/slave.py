"""The XCP slave core: one command packet in, the response packets out. No bus, no clock, no threads.

Time comes in with each call (``now_ns``, the controller's time base: the DAQ clock), and the parameter store is
injected (anything with the ``CalibrationStore`` methods; ``controller_svc.params.ParameterStore`` is one).
``command`` never raises: a truncated, malformed or unknown packet gets an XCP error packet (or, while no
master is connected and for STIM packets, no answer, as the standard says).

Calibration
-----------
* Segment 0 (the CAL area of ``memory.MemoryMap``) has page 0, the working page (RAM), and page 1, the
  reference page (FLASH, read-only over XCP: ERR_WRITE_PROTECTED). Writes outside calibration memory are
  ERR_ACCESS_DENIED.
* Writes are staged in the store and take effect when the controller commits at its next cycle boundary.
  A write is applied per whole parameter and only once the transfer carrying it is complete: a master
  block transfer (DOWNLOAD with n > 6, then DOWNLOAD_NEXT) when its last frame arrives; consecutive
  plain DOWNLOADs while the MTA stops inside a parameter are held until the next DOWNLOAD completes it
  (if the master sends anything else first, the held bytes are applied combined with the parameter's other
  bytes). So a float split across two frames is never seen torn by the controller.
* Limits are the store's own (``stage_many``: range, type, finiteness, cross-field rules): a value beyond
  them is ERR_OUT_OF_RANGE and nothing of the transfer is staged. A float32 is stored as the shortest
  decimal that is the same float32 (what the tool showed), snapped onto a limit it rounds to; writing back
  the bytes a parameter already has changes nothing.
* SET_CAL_PAGE for the ECU selects the page the controller runs on: switching to the reference page stages
  the reference values as the running values (from the next cycle) and keeps the RAM page aside, where the
  master can go on calibrating it; switching back stages the RAM page again. COPY_CAL_PAGE copies either way.

* A data set: between USER_CMD BEGIN_DATA_SET and END_DATA_SET each write is checked alone (name, type, range)
  and collected; END checks the whole set with the cross-field rules and stages all of it, to apply in one
  parameter version, or none of it (ERR_OUT_OF_RANGE, ``last_refusal`` names the rule). So a tool may write a
  set in any order, through states the rules refuse. ABORT_DATA_SET, DISCONNECT or a new store drop the set.
* SET_REQUEST STORE_CAL_REQ hands page 0 (as the master sees it) to the injected ``store_calibration`` and
  answers with RES then EV_STORE_CAL; without one (no parameter folder configured) it is ERR_ACCESS_DENIED.

Identification: GET_ID types 0, 1 and 5 from the ID segment; type 4 offers the injected A2L text for UPLOAD at
``A2L_FILE_BASE``. TRANSPORT_LAYER_CMD GET_SLAVE_ID (CAN device detection) is answered even unconnected.

What is not implemented answers ERR_CMD_UNKNOWN: seed and key (no resource is protected), SHORT_DOWNLOAD (does
not fit classic CAN), DOWNLOAD_MAX, MODIFY_BITS, segment modes (FREEZE), GET_DAQ_LIST_INFO, READ_DAQ, STIM,
programming.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from controller_svc.xcp.core.daq import DaqConfig, DaqProcessor
from controller_svc.xcp.core.memory import A2L_FILE_BASE, CAL_BASE, MemoryMap
from controller_svc.xcp.core.protocol import (
    CAL_PAGE_ALL,
    CAL_PAGE_ECU,
    CAL_PAGE_XCP,
    EV_STORE_CAL,
    MAX_CTO,
    MAX_DTO,
    PID_EV,
    PROTOCOL_LAYER_VERSION,
    STORE_CAL_REQ,
    TL_GET_SLAVE_ID,
    TRANSPORT_LAYER_VERSION,
    UPLOAD_MAX_BYTES,
    XCP_DRIVER_VERSION,
    ChecksumType,
    Cmd,
    Err,
    GetIdType,
    UserCmd,
    err,
    res,
)
from controller_svc.xcp.core.writes import REFERENCE_PAGE, WORKING_PAGE, CalibrationWrites


class CalibrationStore(Protocol):
    """The store operations the slave uses (``ParameterStore`` provides them). Refusals raise ValueError."""

    def values(self, page: str = "working") -> dict[str, float | int]: ...
    def staged(self) -> dict[str, float | int]: ...
    def stage_many(self, values: dict[str, Any], *, source: str = "", op: str = "set") -> None: ...
    def check_page(self, values: dict[str, Any]) -> None: ...
    def set_reference_values(self, values: dict[str, Any]) -> dict: ...
    def check_values(self, values: dict[str, Any]) -> dict[str, float | int]: ...
    def copy_reference_to_working(self, *, source: str = "") -> None: ...


@dataclass(frozen=True, kw_only=True, slots=True)
class SlaveConfig:
    max_bs: int = 42                  # master block mode: frames per block (42 x 6 = 252 bytes)
    min_st_100us: int = 0             # separation time the master keeps between block frames
    max_checksum_block: int = 0x1_0000
    source: str = "xcp"               # the calibration log's source of every write
    cmd_can_id: int | None = None     # the CAN ID of commands, which GET_SLAVE_ID reports (None: not answered)
    daq: DaqConfig = field(default_factory=DaqConfig)

    def __post_init__(self):
        if not 1 <= self.max_bs <= 255 or not 0 <= self.min_st_100us <= 255:
            raise ValueError("max_bs must be in [1, 255] and min_st_100us in [0, 255]")


@dataclass(slots=True)
class SlaveStats:
    commands: int = 0
    errors: int = 0
    ignored: int = 0            # packets not answered (not connected, STIM, empty)
    writes_applied: int = 0     # transfers staged in the store
    writes_refused: int = 0
    held_refused: int = 0       # held partial writes that turned out invalid when the master moved on
    blocks_aborted: int = 0
    internal_errors: int = 0    # exceptions caught by the last-resort guard (a bug if ever nonzero)


class XcpSlave(CalibrationWrites):
    def __init__(self, memory: MemoryMap, store: CalibrationStore, config: SlaveConfig | None = None, *,
                 measurement: Callable[[], bytes] | None = None, a2l: Callable[[], bytes] | None = None,
                 store_calibration: Callable[[dict[str, float | int]], None] | None = None,
                 on_reference_change: Callable[[dict[str, tuple]], None] | None = None):
        self.memory = memory
        self.config = config or SlaveConfig()
        self.store = store
        self._measurement = measurement
        self._a2l = a2l
        self._a2l_bytes: bytes | None = None
        self._store_calibration = store_calibration
        self._on_reference_change = on_reference_change   # name -> (old, new) of a COPY_CAL_PAGE into page 1
        self._ref_running: dict[str, float | int] = {}    # what switching to page 1 staged as the running values
        self.daq = DaqProcessor(self.config.daq, self._readable)
        self.stats = SlaveStats()
        self.connected = False
        self.mta = 0
        self.ecu_page = WORKING_PAGE
        self.xcp_page = WORKING_PAGE
        self._ram: dict[str, float | int] | None = None   # the RAM page while the ECU runs the reference page
        self._txn = None
        self.data_set: dict[str, float | int] | None = None   # a USER_CMD data set being written
        self.last_refusal = ""
        self._handlers: dict[int, Callable[[bytes, int], list[bytes]]] = {
            Cmd.CONNECT: self._connect, Cmd.DISCONNECT: self._disconnect, Cmd.GET_STATUS: self._get_status,
            Cmd.SYNCH: self._synch, Cmd.GET_COMM_MODE_INFO: self._comm_mode_info, Cmd.GET_ID: self._get_id,
            Cmd.SET_MTA: self._set_mta, Cmd.UPLOAD: self._upload, Cmd.SHORT_UPLOAD: self._short_upload,
            Cmd.BUILD_CHECKSUM: self._build_checksum, Cmd.DOWNLOAD: self._download,
            Cmd.DOWNLOAD_NEXT: self._download_next, Cmd.SET_CAL_PAGE: self._set_cal_page,
            Cmd.GET_CAL_PAGE: self._get_cal_page, Cmd.GET_PAG_PROCESSOR_INFO: self._pag_info,
            Cmd.COPY_CAL_PAGE: self._copy_cal_page,
            Cmd.GET_DAQ_PROCESSOR_INFO: self._daq_processor_info,
            Cmd.GET_DAQ_RESOLUTION_INFO: self._daq_resolution_info, Cmd.GET_DAQ_EVENT_INFO: self._daq_event_info,
            Cmd.FREE_DAQ: self._free_daq, Cmd.ALLOC_DAQ: self._alloc_daq, Cmd.ALLOC_ODT: self._alloc_odt,
            Cmd.ALLOC_ODT_ENTRY: self._alloc_odt_entry, Cmd.SET_DAQ_PTR: self._set_daq_ptr,
            Cmd.WRITE_DAQ: self._write_daq, Cmd.SET_DAQ_LIST_MODE: self._set_daq_list_mode,
            Cmd.GET_DAQ_LIST_MODE: self._get_daq_list_mode, Cmd.START_STOP_DAQ_LIST: self._start_stop_daq_list,
            Cmd.START_STOP_SYNCH: self._start_stop_synch, Cmd.GET_DAQ_CLOCK: self._get_daq_clock,
            Cmd.SET_REQUEST: self._set_request, Cmd.GET_SEGMENT_INFO: self._segment_info,
            Cmd.GET_PAGE_INFO: self._page_info, Cmd.CLEAR_DAQ_LIST: self._clear_daq_list,
            Cmd.TRANSPORT_LAYER_CMD: self._transport_layer_cmd, Cmd.USER_CMD: self._user_cmd,
        }

    # --- wiring --------------------------------------------------------------------------------------
    def bind_store(self, store: CalibrationStore) -> None:
        """Serve another store (a fresh controller): pages back to RAM, transfers dropped, DAQ kept."""
        if store is self.store:
            return
        self.store = store
        self.ecu_page = self.xcp_page = WORKING_PAGE
        self._ram = None
        self._txn = None
        self.data_set = None

    def set_measurement(self, provider: Callable[[], bytes] | None) -> None:
        """``provider()`` returns the measurement area's bytes for the current cycle (called only on demand)."""
        self._measurement = provider

    # --- entry points --------------------------------------------------------------------------------
    def command(self, packet: bytes, now_ns: int) -> list[bytes]:
        """The response packets to one command packet (none while disconnected, for STIM and mid-block)."""
        try:
            return self._command(bytes(packet), now_ns)
        except Exception as exc:  # the last resort: a slave must answer, never crash the controller
            self.stats.internal_errors += 1
            self.last_refusal = f"internal error: {type(exc).__name__}: {exc}"
            self._txn = None
            return [err(Err.GENERIC)] if self.connected else []

    def on_event(self, event: int, t_ns: int) -> list[bytes]:
        """The DAQ packets of event ``event`` at time ``t_ns`` (call at the end of each controller cycle)."""
        if not self.connected or not self.daq.running:
            return []
        try:
            return self.daq.on_event(event, t_ns, self._snapshot_reader())
        except Exception as exc:
            self.stats.internal_errors += 1
            self.last_refusal = f"internal error in DAQ: {type(exc).__name__}: {exc}"
            return []

    def _command(self, pkt: bytes, now_ns: int) -> list[bytes]:
        if not pkt:
            self.stats.ignored += 1
            return []
        pid = pkt[0]
        if not self.connected and pid != Cmd.CONNECT and not self._is_get_slave_id(pkt):
            self.stats.ignored += 1
            return []
        if pid < Cmd.LEVEL_1_COMMAND:   # STIM: not supported, nothing to answer
            self.stats.ignored += 1
            return []
        self.stats.commands += 1
        if pid not in (Cmd.DOWNLOAD, Cmd.DOWNLOAD_NEXT):
            self._settle_transfer()
        handler = self._handlers.get(pid)
        out = handler(pkt, now_ns) if handler is not None else [err(Err.CMD_UNKNOWN)]
        self.stats.errors += sum(1 for p in out if p[0] == 0xFE and pid != Cmd.SYNCH)
        return out

    # --- memory --------------------------------------------------------------------------------------
    def page_values(self, page: int) -> dict[str, float | int]:
        """The values of calibration page ``page`` as the master sees it (page 0 includes staged writes)."""
        if page == REFERENCE_PAGE:
            return self.store.values("reference")
        if self.ecu_page == REFERENCE_PAGE and self._ram is not None:
            values = dict(self._ram)
        else:
            values = self.store.values("working")
            values.update(self.store.staged())
        if self.data_set:
            values.update(self.data_set)
        return values

    def _readable(self, address: int, n: int) -> bool:
        return n > 0 and self.memory.segment_of(address, n) is not None

    def read(self, address: int, n: int, page: int | None = None) -> bytes | None:
        """``n`` bytes at ``address`` (calibration memory from ``page``, default the XCP page), or None."""
        if n > 0 and self._a2l_bytes is not None and address >= A2L_FILE_BASE \
                and address + n <= A2L_FILE_BASE + len(self._a2l_bytes):
            return self._a2l_bytes[address - A2L_FILE_BASE:address - A2L_FILE_BASE + n]
        seg = self.memory.segment_of(address, n) if n > 0 else None
        if seg is None:
            return None
        off = address - seg.base
        if seg.kind == "cal":
            image = self.memory.pack_cal(self.page_values(self.xcp_page if page is None else page))
        elif seg.kind == "meas":
            image = self._measurement_image()
        else:
            image = self.memory.id_image
        return image[off:off + n]

    def _measurement_image(self) -> bytes:
        image = self._measurement() if self._measurement is not None else b""
        size = self.memory.meas_segment.size
        return image[:size].ljust(size, b"\0")

    def _snapshot_reader(self) -> Callable[[int, int], bytes]:
        """A reader over one snapshot of the memory (DAQ: every list of an event sees the same cycle)."""
        cache: dict[str, bytes] = {}

        def read(address: int, n: int) -> bytes:
            seg = self.memory.segment_of(address, n)
            if seg is None:
                return bytes(n)
            if seg.kind not in cache:
                if seg.kind == "cal":
                    cache["cal"] = self.memory.pack_cal(self.page_values(self.ecu_page))
                elif seg.kind == "meas":
                    cache["meas"] = self._measurement_image()
                else:
                    cache["id"] = self.memory.id_image
            off = address - seg.base
            return cache[seg.kind][off:off + n]

        return read

    # --- session -------------------------------------------------------------------------------------
    def _connect(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        if pkt[1] not in (0, 1):
            return [err(Err.OUT_OF_RANGE)]
        self.connected = True
        resource = 0x01 | 0x04                     # CAL/PAG and DAQ; no STIM, no PGM
        comm_mode_basic = 0x80                     # OPTIONAL (GET_COMM_MODE_INFO); Intel; granularity BYTE
        return [res(resource, comm_mode_basic, MAX_CTO, MAX_DTO & 0xFF, MAX_DTO >> 8, PROTOCOL_LAYER_VERSION,
                    TRANSPORT_LAYER_VERSION)]

    def _disconnect(self, _pkt: bytes, _now: int) -> list[bytes]:
        self.daq.free()
        self._txn = None
        self.data_set = None
        self.connected = False
        return [res()]

    def _get_status(self, _pkt: bytes, _now: int) -> list[bytes]:
        session = 0x40 if self.daq.running else 0x00
        return [res(session, 0x00, 0x00, 0x00, 0x00)]

    def _synch(self, _pkt: bytes, _now: int) -> list[bytes]:
        return [err(Err.CMD_SYNCH)]

    def _comm_mode_info(self, _pkt: bytes, _now: int) -> list[bytes]:
        c = self.config
        return [res(0x00, 0x01, 0x00, c.max_bs, c.min_st_100us, 0x00, XCP_DRIVER_VERSION)]   # MASTER_BLOCK_MODE

    def _get_id(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        try:
            kind = GetIdType(pkt[1])
        except ValueError:
            kind = None
        if kind is GetIdType.ASAM_MC2_UPLOAD and self._a2l is not None:
            if self._a2l_bytes is None:
                self._a2l_bytes = self._a2l()
            self.mta = A2L_FILE_BASE
            return [res(0x00, 0x00, 0x00, *len(self._a2l_bytes).to_bytes(4, "little"))]
        if kind is None or kind not in self.memory.id_addresses:
            return [res(0x00, 0x00, 0x00, 0, 0, 0, 0)]     # this type is not available: length 0
        address, raw = self.memory.id_addresses[kind]
        self.mta = address
        return [res(0x00, 0x00, 0x00, *len(raw).to_bytes(4, "little"))]

    # --- memory access -------------------------------------------------------------------------------
    def _set_mta(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 8:
            return [err(Err.CMD_SYNTAX)]
        if pkt[3] != 0:
            return [err(Err.OUT_OF_RANGE)]
        self.mta = int.from_bytes(pkt[4:8], "little")
        return [res()]

    def _upload_at(self, address: int, n: int) -> list[bytes]:
        if not 1 <= n <= UPLOAD_MAX_BYTES:
            return [err(Err.OUT_OF_RANGE)]
        data = self.read(address, n)
        if data is None:
            return [err(Err.ACCESS_DENIED)]
        self.mta = address + n
        return [res(*data)]

    def _upload(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        return self._upload_at(self.mta, pkt[1])

    def _short_upload(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 8:
            return [err(Err.CMD_SYNTAX)]
        if pkt[3] != 0:
            return [err(Err.OUT_OF_RANGE)]
        return self._upload_at(int.from_bytes(pkt[4:8], "little"), pkt[1])

    def _build_checksum(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 8:
            return [err(Err.CMD_SYNTAX)]
        size = int.from_bytes(pkt[4:8], "little")
        if not 1 <= size <= self.config.max_checksum_block:
            return [err(Err.OUT_OF_RANGE, 0, 0, *self.config.max_checksum_block.to_bytes(4, "little"))]
        data = self.read(self.mta, size)
        if data is None:
            return [err(Err.ACCESS_DENIED)]
        self.mta += size
        crc = zlib.crc32(data) & 0xFFFF_FFFF
        return [res(ChecksumType.XCP_CRC_32, 0x00, 0x00, *crc.to_bytes(4, "little"))]

    # --- pages ---------------------------------------------------------------------------------------
    def _set_cal_page(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        mode, segment, page = pkt[1], pkt[2], pkt[3]
        if mode & ~(CAL_PAGE_ECU | CAL_PAGE_XCP | CAL_PAGE_ALL) or not mode & (CAL_PAGE_ECU | CAL_PAGE_XCP):
            return [err(Err.MODE_NOT_VALID)]
        if not mode & CAL_PAGE_ALL and segment != 0:
            return [err(Err.SEGMENT_NOT_VALID)]
        if page not in (WORKING_PAGE, REFERENCE_PAGE):
            return [err(Err.PAGE_NOT_VALID)]
        if mode & CAL_PAGE_ECU and page != self.ecu_page:
            try:
                self._switch_ecu_page(page)
            except ValueError as exc:
                self.last_refusal = str(exc)
                return [err(Err.GENERIC)]
        if mode & CAL_PAGE_XCP:
            self.xcp_page = page
        return [res()]

    def _switch_ecu_page(self, page: int) -> None:
        source = self.config.source
        if page == REFERENCE_PAGE:
            ram = self.page_values(WORKING_PAGE)
            self._ref_running = self.store.values("reference")
            self.store.stage_many(self._ref_running, source=source, op="set_cal_page")
            self._ram = ram
        else:
            # Another writer (the dashboard) changed running values while page 1 ran: its values are kept.
            running = self.store.values("working") | self.store.staged()
            image = dict(self._ram or {})
            image.update({n: v for n, v in running.items() if self._ref_running.get(n, v) != v})
            self.store.stage_many(image, source=source, op="set_cal_page")
            self._ram = None
        self.ecu_page = page

    def _get_cal_page(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 3:
            return [err(Err.CMD_SYNTAX)]
        mode, segment = pkt[1], pkt[2]
        if mode not in (CAL_PAGE_ECU, CAL_PAGE_XCP):
            return [err(Err.MODE_NOT_VALID)]
        if segment != 0:
            return [err(Err.SEGMENT_NOT_VALID)]
        return [res(0x00, 0x00, self.ecu_page if mode == CAL_PAGE_ECU else self.xcp_page)]

    def _pag_info(self, _pkt: bytes, _now: int) -> list[bytes]:
        return [res(1, 0x00)]     # one segment, no FREEZE

    def _copy_cal_page(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 5:
            return [err(Err.CMD_SYNTAX)]
        src_seg, src_page, dst_seg, dst_page = pkt[1], pkt[2], pkt[3], pkt[4]
        if src_seg != 0 or dst_seg != 0:
            return [err(Err.SEGMENT_NOT_VALID)]
        if src_page not in (0, 1) or dst_page not in (0, 1):
            return [err(Err.PAGE_NOT_VALID)]
        if src_page == dst_page:
            return [res()]
        source = self.config.source
        try:
            if dst_page == WORKING_PAGE:
                if self.ecu_page == REFERENCE_PAGE:
                    self._ram = self.store.values("reference")
                else:
                    self.store.copy_reference_to_working(source=source)
            else:
                ram = self.page_values(WORKING_PAGE)
                changes = self.store.set_reference_values(ram)
                if changes and self._on_reference_change is not None:
                    self._on_reference_change(changes)
                if self.ecu_page == REFERENCE_PAGE:     # the controller runs the reference page: it follows
                    self.store.stage_many(ram, source=source, op="copy_cal_page")
        except ValueError as exc:
            self.last_refusal = str(exc)
            return [err(Err.GENERIC)]
        return [res()]

    def _segment_info(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 5:
            return [err(Err.CMD_SYNTAX)]
        mode, segment, info = pkt[1], pkt[2], pkt[3]
        if segment != 0:
            return [err(Err.SEGMENT_NOT_VALID)]
        cal = self.memory.cal_segment
        if mode == 0 and info in (0, 1):
            return [res(0x00, 0x00, 0x00, *(CAL_BASE if info == 0 else cal.size).to_bytes(4, "little"))]
        if mode == 1:          # two pages, address extension 0, no address mapping, no compression or encryption
            return [res(2, 0x00, 0x00, 0x00, 0x00)]
        return [err(Err.OUT_OF_RANGE)]      # mode 2: the segment has no address mapping

    def _page_info(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        segment, page = pkt[2], pkt[3]
        if segment != 0:
            return [err(Err.SEGMENT_NOT_VALID)]
        if page not in (WORKING_PAGE, REFERENCE_PAGE):
            return [err(Err.PAGE_NOT_VALID)]
        # ECU and XCP read access with or without the other (the A2L's DONT_CARE); XCP writes page 0 only
        return [res(0x3F if page == WORKING_PAGE else 0x0F, 0x00)]

    # --- services ------------------------------------------------------------------------------------
    def _set_request(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        if pkt[1] != STORE_CAL_REQ:
            return [err(Err.OUT_OF_RANGE)]     # DAQ lists are not stored (no resume mode)
        if self._store_calibration is None:
            self.last_refusal = "SET_REQUEST: no folder to store calibration data in (--param-dir)"
            return [err(Err.ACCESS_DENIED)]
        try:
            self._store_calibration(self.page_values(WORKING_PAGE))
        except (OSError, ValueError) as exc:
            self.last_refusal = f"SET_REQUEST: storing the calibration data failed: {exc}"
            return [err(Err.GENERIC)]
        return [res(), bytes((PID_EV, EV_STORE_CAL))]

    def _user_cmd(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        try:
            sub = UserCmd(pkt[1])
        except ValueError:
            return [err(Err.OUT_OF_RANGE)]
        if sub is UserCmd.BEGIN_DATA_SET:
            if self.data_set is not None:
                return [err(Err.SEQUENCE)]
            self.data_set = {}
            return [res()]
        if self.data_set is None:
            return [err(Err.SEQUENCE)]
        values, self.data_set = self.data_set, None
        if sub is UserCmd.ABORT_DATA_SET or not values:
            return [res()]
        return [self._stage(values, op="data_set", what="data set refused: ")]

    def _is_get_slave_id(self, pkt: bytes) -> bool:
        return (len(pkt) >= 6 and pkt[0] == Cmd.TRANSPORT_LAYER_CMD and pkt[1] == TL_GET_SLAVE_ID
                and self.config.cmd_can_id is not None)

    def _transport_layer_cmd(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        if pkt[1] != TL_GET_SLAVE_ID or self.config.cmd_can_id is None:
            return [err(Err.CMD_UNKNOWN)]
        if len(pkt) < 6 or pkt[2:5] != b"XCP" or pkt[5] not in (0, 1):
            return [err(Err.CMD_SYNTAX)]
        echo = b"XCP" if pkt[5] == 0 else bytes(~b & 0xFF for b in b"XCP")   # mode 1: confirm by inverse echo
        return [res(*echo, *self.config.cmd_can_id.to_bytes(4, "little"))]

    # --- DAQ -----------------------------------------------------------------------------------------
    def _daq_processor_info(self, _pkt: bytes, _now: int) -> list[bytes]:
        return [self.daq.processor_info()]

    def _daq_resolution_info(self, _pkt: bytes, _now: int) -> list[bytes]:
        return [self.daq.resolution_info()]

    def _daq_event_info(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        event = int.from_bytes(pkt[2:4], "little")
        address, raw = self.memory.id_addresses[None]
        out = self.daq.event_info(event, len(raw))
        if out[0] == 0xFF:
            self.mta = address
        return [out]

    def _free_daq(self, _pkt: bytes, _now: int) -> list[bytes]:
        return [self.daq.free()]

    def _clear_daq_list(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.clear_list(int.from_bytes(pkt[2:4], "little"))]

    def _alloc_daq(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.alloc_daq(int.from_bytes(pkt[2:4], "little"))]

    def _alloc_odt(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 5:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.alloc_odt(int.from_bytes(pkt[2:4], "little"), pkt[4])]

    def _alloc_odt_entry(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 6:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.alloc_odt_entry(int.from_bytes(pkt[2:4], "little"), pkt[4], pkt[5])]

    def _set_daq_ptr(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 6:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.set_ptr(int.from_bytes(pkt[2:4], "little"), pkt[4], pkt[5])]

    def _write_daq(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 8:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.write(pkt[1], pkt[2], pkt[3], int.from_bytes(pkt[4:8], "little"))]

    def _set_daq_list_mode(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 8:
            return [err(Err.CMD_SYNTAX)]
        daq, event = struct.unpack_from("<HH", pkt, 2)
        return [self.daq.set_list_mode(pkt[1], daq, event, pkt[6], pkt[7])]

    def _get_daq_list_mode(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.get_list_mode(int.from_bytes(pkt[2:4], "little"))]

    def _start_stop_daq_list(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 4:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.start_stop_list(pkt[1], int.from_bytes(pkt[2:4], "little"))]

    def _start_stop_synch(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            return [err(Err.CMD_SYNTAX)]
        return [self.daq.start_stop_synch(pkt[1])]

    def _get_daq_clock(self, _pkt: bytes, now_ns: int) -> list[bytes]:
        return [res(0x00, 0x00, 0x00, *self.daq.timestamp(now_ns).to_bytes(4, "little"))]


def describe_error(code: int) -> str:
    try:
        return f"ERR_{Err(code).name}"
    except ValueError:
        return f"error 0x{code:02X}"


__all__ = ["REFERENCE_PAGE", "WORKING_PAGE", "CalibrationStore", "SlaveConfig", "XcpSlave", "describe_error"]
