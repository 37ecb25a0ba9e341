"""A session as CANape opens it, by pyxcp, against the real-time controller beside the real-time plant.

Connect, GET_COMM_MODE_INFO, the EPK by SHORT_UPLOAD at the A2L's ADDR_EPK, BUILD_CHECKSUM of page 0 and page 1
against a CRC-32 (zlib) of the bytes uploaded, SET_CAL_PAGE with the ALL bit, a DAQ list packed as CANape packs
it (7 data bytes per ODT, 3 in the first after the 4-byte timestamp, signals split across ODTs), selected and
started by START_STOP_SYNCH; meanwhile GET_DAQ_CLOCK once a second for 20 s, regressed against the host's
monotonic clock.

The clock check is the one a master's time correlation makes: each reading is placed at the midpoint of its
request and answer, so only readings whose round trip was short (≤ 4 ms) are used; a VM stall during one
request lengthens its round trip and drops that reading, never shifts the fit.
"""

from __future__ import annotations

import itertools
import re
import struct
import time
import zlib

import numpy as np
import pytest

from controller_svc.calfiles import a2l_for_controller
from controller_svc.params.store import parameter_specs
from controller_svc.xcp.core.memory import MEAS_BASE, MemoryMap
from controller_svc.xcp.core.signals import SIGNALS
from hil.contract import load_codec
from tests.xcp.xcplib import XCP_RES, pyxcp_master, write_pyxcp_config

pytestmark = pytest.mark.slow

MEMORY = MemoryMap(parameter_specs())
NAMES = [s.name for s in SIGNALS]
FIRST = NAMES.index("status.mode")         # status.mode .. status.input_age_cycles: 7 u32, 28 bytes
RUN = 7
CYCLE = NAMES.index("status.cycle") - FIRST
PIECES = [3, 7, 7, 7, 4]                    # CANape: 3 bytes after the timestamp, then 7 per ODT
MAX_RTT_NS = 4_000_000
TICK_NS = 10_000


def _daq_clock(x) -> tuple[int, int, int]:
    """(host midpoint ns, slave ticks, round trip ns) of one GET_DAQ_CLOCK."""
    from pyxcp import types as T

    t0 = time.monotonic_ns()
    resp = x.transport.request(T.Command.GET_DAQ_CLOCK)
    t1 = time.monotonic_ns()
    return (t0 + t1) // 2, int.from_bytes(bytes(resp[3:7]), "little"), t1 - t0


def test_a_canape_like_session_and_the_daq_clock_against_the_host_clock(realtime_pair, broker, tmp_path):
    _, listener, _ = realtime_pair
    listener.wait_for(lambda b: len(b.statuses) >= 20, "20 CTRL_STATUS of the running pair")
    a2l = a2l_for_controller()
    epk_address = int(re.search(r"ADDR_EPK 0x([0-9A-F]+)", a2l).group(1), 16)
    epk = re.search(r'\bEPK "([^"]+)"', a2l).group(1)
    size = MEMORY.cal_segment.size
    config = write_pyxcp_config(tmp_path / "pyxcp_conf.py", broker.channel, timeout_s=5.0)
    with pyxcp_master(config) as x:
        x.connect()
        x.getCommModeInfo()
        got = b"".join(bytes(x.shortUpload(min(7, len(epk) - off), epk_address + off))   # 7 bytes a frame
                       for off in range(0, len(epk), 7))
        assert got.decode() == epk
        for page in (0, 1):
            x.setCalPage(0x02, 0, page)                           # the XCP driver's page
            x.setMta(MEMORY.cal_segment.base)
            crc = x.buildChecksum(size)
            x.setMta(MEMORY.cal_segment.base)
            assert crc.checksum == zlib.crc32(bytes(x.fetch(size))), f"page {page}"
        x.setCalPage(0x83, 0, 0)                                  # ECU and XCP, every segment: page 0
        x.freeDaq()
        x.allocDaq(1)
        x.allocOdt(0, len(PIECES))
        for odt in range(len(PIECES)):
            x.allocOdtEntry(0, odt, 1)
        address = MEAS_BASE + 4 * FIRST
        for odt, n in enumerate(PIECES):
            x.setDaqPtr(0, odt, 0)
            x.writeDaq(0xFF, n, 0, address)
            address += n
        x.setDaqListMode(0x10, 0, 0, 1, 0)                        # timestamped, event 0, every cycle
        x.startStopDaqList(0x02, 0)                               # select
        first_frame = len(listener.snapshot()[0])
        before = _daq_clock(x)
        x.startStopSynch(0x01)                                    # start the selected lists
        readings = []
        for _ in range(20):
            start = time.monotonic()
            for _ in range(5):                                    # a reading with a short round trip
                reading = _daq_clock(x)
                if reading[2] <= MAX_RTT_NS:
                    break
            readings.append(reading)
            time.sleep(max(0.0, 1.0 - (time.monotonic() - start)))
        x.startStopSynch(0x00)
        after = _daq_clock(x)
        x.disconnect()
    frames = listener.snapshot()[0][first_frame:]

    host, ticks, rtt = (np.array(v, dtype=float) for v in zip(*readings, strict=True))
    keep = rtt <= MAX_RTT_NS
    assert keep.sum() >= 15, f"round trips (ms): {np.round(rtt / 1e6, 2).tolist()}"
    slave_ns = np.unwrap(ticks[keep], period=2**32) * TICK_NS
    slope, intercept = np.polyfit(host[keep], slave_ns, 1)
    residual_ms = np.abs(slave_ns - (slope * host[keep] + intercept)) / 1e6
    print(f"\nDAQ clock: slope {slope:.6f}, residual p99 {np.percentile(residual_ms, 99):.3f} ms, "
          f"{keep.sum()} of {len(keep)} readings")
    assert abs(slope - 1.0) <= 1e-3
    assert np.percentile(residual_ms, 99) <= 2.0

    # The DAQ: every cycle's five ODTs, reassembled by address, one snapshot each (the cycle counts up).
    # The DAQ: each cycle's five ODTs, reassembled by address, are one snapshot: the cycle whose CTRL_STATUS went
    # out just before them (the slave samples once the cycle's frames are sent).
    codec = load_codec()
    status_id = codec.spec("CTRL_STATUS").frame_id
    daq = [(fid, d) for fid, d in frames if (fid == XCP_RES and d[0] < 0xFC) or fid == status_id]
    assert all(len(d) == 1 + (4 if d[0] == 0 else 0) + PIECES[d[0]] for fid, d in daq if fid == XCP_RES), \
        "the packing, frame by frame"
    samples, current, echo = [], None, None
    for fid, d in daq:
        if fid == status_id:
            echo = int(codec.db.decode_message(fid, d, decode_choices=False)["CycleEcho"])
        elif d[0] == 0:
            current = [int.from_bytes(d[1:5], "little"), bytes(d[5:8]), echo]
            samples.append(current)
        elif current is not None:
            current[1] += bytes(d[1:1 + PIECES[d[0]]])
    whole = [(ts, raw, e) for ts, raw, e in samples if len(raw) == 4 * RUN and e is not None]
    assert len(whole) >= 100, f"{len(whole)} whole samples in 20 s"
    mismatched = [(struct.unpack_from("<I", raw, 4 * CYCLE)[0], e) for _, raw, e in whole
                  if struct.unpack_from("<I", raw, 4 * CYCLE)[0] % 65536 != e]
    assert not mismatched, f"samples not of the cycle just answered: {mismatched[:5]} of {len(whole)}"
    stamps = [ts for ts, _, _ in whole]
    assert all(b > a for a, b in itertools.pairwise(stamps)), "DAQ timestamps increase"
    assert before[1] <= stamps[0] and stamps[-1] <= after[1], "DAQ stamps and GET_DAQ_CLOCK: one clock"
    assert any(s % 1000 for s in stamps), "stamps are the free-running clock, not cycle x 10 ms"
