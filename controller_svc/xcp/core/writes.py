"""Calibration writes of the XCP slave: DOWNLOAD, DOWNLOAD_NEXT and master block transfers, each applied whole
(see ``slave``'s module doc). A base of ``XcpSlave``, kept apart so the command set has room: it uses the slave's
``memory``, ``store``, ``config``, ``stats``, ``mta``, pages and ``page_values``."""

from __future__ import annotations

from dataclasses import dataclass

from controller_svc.xcp.core.memory import CAL_BASE, SLOT_BYTES, pack_f32
from controller_svc.xcp.core.protocol import DOWNLOAD_MAX_BYTES, Err, err, res

WORKING_PAGE = 0
REFERENCE_PAGE = 1


@dataclass(slots=True)
class _Transfer:
    data: dict[int, int]     # address -> byte written
    cursor: int              # the address the next frame of this transfer writes (the MTA)
    remaining: int           # bytes a master block still owes (0: not in a block)


class CalibrationWrites:
    """The transfer state and the download commands (a base class of ``XcpSlave``)."""

    _txn: _Transfer | None = None
    data_set: dict[str, float | int] | None = None

    # --- calibration writes --------------------------------------------------------------------------
    def _write_check(self, address: int, n: int) -> bytes | None:
        """The error for writing [address, address + n) on the XCP page, or None if it may be written."""
        seg = self.memory.segment_of(address, n)
        if seg is None or seg.kind != "cal":
            return err(Err.ACCESS_DENIED)
        if self.xcp_page == REFERENCE_PAGE:
            return err(Err.WRITE_PROTECTED)
        return None

    def _download(self, pkt: bytes, _now: int) -> list[bytes]:
        if len(pkt) < 2:
            self._abort_block()
            return [err(Err.CMD_SYNTAX)]
        n = pkt[1]
        in_frame = min(n, DOWNLOAD_MAX_BYTES)
        if n == 0 or len(pkt) < 2 + in_frame:
            self._abort_block()
            return [err(Err.CMD_SYNTAX) if n else err(Err.OUT_OF_RANGE)]
        txn = self._txn
        if txn is not None and txn.remaining:
            if n == txn.remaining and self.mta == txn.cursor:
                # pyxcp 0.29 sends a block's last frame as DOWNLOAD (not DOWNLOAD_NEXT) when the block holds
                # one full frame plus a remainder; it carries exactly what the block still owes: continue it.
                return self._add(pkt[2:2 + in_frame], n)
            self._abort_block()
            txn = None
        if txn is not None and self.mta != txn.cursor:
            self._settle_transfer()
            txn = None
        if n > DOWNLOAD_MAX_BYTES and n > self.config.max_bs * DOWNLOAD_MAX_BYTES:
            return [err(Err.OUT_OF_RANGE)]
        problem = self._write_check(self.mta, n)
        if problem is not None:
            if txn is not None:
                self._settle_transfer()
            return [problem]
        if txn is None:
            self._txn = _Transfer(data={}, cursor=self.mta, remaining=0)
        self._txn.remaining = n
        return self._add(pkt[2:2 + in_frame], n)

    def _download_next(self, pkt: bytes, _now: int) -> list[bytes]:
        txn = self._txn
        if txn is None or not txn.remaining:
            return [err(Err.SEQUENCE)]
        if len(pkt) < 2:
            self._abort_block()
            return [err(Err.CMD_SYNTAX)]
        n = pkt[1]
        expected = txn.remaining
        if n != expected:
            self._abort_block()
            return [err(Err.SEQUENCE, expected & 0xFF)]
        in_frame = min(n, DOWNLOAD_MAX_BYTES)
        if len(pkt) < 2 + in_frame:
            self._abort_block()
            return [err(Err.CMD_SYNTAX)]
        return self._add(pkt[2:2 + in_frame], n)

    def _add(self, data: bytes, n: int) -> list[bytes]:
        """Add one frame's bytes to the open transfer; answer when the frame ends a block or a plain DOWNLOAD."""
        txn = self._txn
        for i, b in enumerate(data):
            txn.data[self.mta + i] = b
        self.mta += len(data)
        txn.cursor = self.mta
        txn.remaining = n - len(data)
        if txn.remaining:
            return []                                  # inside a master block: the slave stays silent
        if CAL_BASE <= self.mta < self.memory.cal_segment.base + self.memory.cal_segment.size \
                and (self.mta - CAL_BASE) % SLOT_BYTES:
            return [res()]                             # ends inside a parameter: held for the next DOWNLOAD
        self._txn = None
        return [self._apply(txn)]

    def _abort_block(self) -> None:
        if self._txn is not None and self._txn.remaining:
            self.stats.blocks_aborted += 1
            self._txn = None

    def _settle_transfer(self) -> None:
        """Another command came: a broken block is dropped, held bytes of a plain DOWNLOAD are applied."""
        txn = self._txn
        if txn is None:
            return
        self._txn = None
        if txn.remaining:
            self.stats.blocks_aborted += 1
            return
        if self._apply(txn)[0] == 0xFE:
            self.stats.held_refused += 1

    def _apply(self, txn: _Transfer) -> bytes:
        """Validate a complete transfer and stage it (all of it or nothing): the response packet."""
        mem = self.memory
        view = self.page_values(WORKING_PAGE)
        slots: dict[int, bytearray] = {}
        for address, byte in sorted(txn.data.items()):
            index = (address - CAL_BASE) // SLOT_BYTES
            entry = mem.cal[index]
            raw = slots.get(index)
            if raw is None:
                raw = slots[index] = bytearray(mem.slot_bytes(entry, view[entry.name]))
            raw[(address - CAL_BASE) % SLOT_BYTES] = byte
        values: dict[str, float | int] = {}
        for index, raw in slots.items():
            entry = mem.cal[index]
            if bytes(raw) == mem.slot_bytes(entry, view[entry.name]):
                continue                               # the bytes it already has: the exact value stays
            value = mem.decode_slot(entry, bytes(raw))
            if entry.type == "f32" and not entry.lower <= value <= entry.upper:
                for limit in (entry.lower, entry.upper):
                    if pack_f32(value) == pack_f32(limit):
                        value = limit                  # the float32 nearest the limit is the limit
            values[entry.name] = value
        if not values:
            return res()
        if self.data_set is not None:   # a data set: each value alone now, the rules across them at its end
            try:
                self.data_set.update(self.store.check_values(values))
            except ValueError as exc:
                self.stats.writes_refused += 1
                self.last_refusal = str(exc)
                return err(Err.OUT_OF_RANGE)
            return res()
        return self._stage(values, op="set")

    def _stage(self, values: dict[str, float | int], *, op: str, what: str = "") -> bytes:
        """Stage ``values`` for the page the ECU runs (all or nothing): the response packet."""
        try:
            if self.ecu_page == REFERENCE_PAGE and self._ram is not None:
                image = dict(self._ram)
                image.update(values)
                self.store.check_page(image)
                self._ram = image
            else:
                self.store.stage_many(values, source=self.config.source, op=op)
        except ValueError as exc:
            self.stats.writes_refused += 1
            self.last_refusal = what + str(exc)
            return err(Err.OUT_OF_RANGE)
        self.stats.writes_applied += 1
        return res()
