"""The slave's services beyond calibration and DAQ: segment and page info, CLEAR_DAQ_LIST, GET_SLAVE_ID, the A2L
by GET_ID type 4, SET_REQUEST and USER_CMD data sets. Responses are parsed with pyxcp's own structures."""

from __future__ import annotations

import struct
import zlib

import pytest
from pyxcp import types as T

from controller_svc.params.store import ParameterStore
from controller_svc.xcp.core.memory import CAL_BASE, MemoryMap
from controller_svc.xcp.core.protocol import Cmd, Err, UserCmd
from controller_svc.xcp.core.slave import SlaveConfig, XcpSlave
from tests.xcp.test_slave_core import Rig

F32 = struct.Struct("<f")
START = "steering_ratio.transition_start_speed_mps"
END = "steering_ratio.transition_end_speed_mps"


@pytest.fixture
def rig():
    r = Rig()
    r.connect()
    return r


def test_segment_info_describes_the_calibration_segment_as_the_a2l_does(rig):
    info = T.GetSegmentInfoMode1Response.parse(rig.ok(Cmd.GET_SEGMENT_INFO, 1, 0, 0, 0), byteOrder="INTEL")
    assert (info.maxPages, info.addressExtension, info.maxMapping) == (2, 0, 0)
    address = T.GetSegmentInfoMode0Response.parse(rig.ok(Cmd.GET_SEGMENT_INFO, 0, 0, 0, 0), byteOrder="INTEL")
    length = T.GetSegmentInfoMode0Response.parse(rig.ok(Cmd.GET_SEGMENT_INFO, 0, 0, 1, 0), byteOrder="INTEL")
    assert (address.basicInfo, length.basicInfo) == (CAL_BASE, 4 * len(ParameterStore.specs()))
    assert rig.error(Cmd.GET_SEGMENT_INFO, 2, 0, 0, 0) == Err.OUT_OF_RANGE     # no address mapping
    assert rig.error(Cmd.GET_SEGMENT_INFO, 1, 1, 0, 0) == Err.SEGMENT_NOT_VALID


def test_page_info_lets_the_master_write_page_0_only(rig):
    pages = [T.PagePropertiesInfo.from_raw(T.GetPageInfoResponse.parse(rig.ok(Cmd.GET_PAGE_INFO, 0, 0, p),
                                                                        byteOrder="INTEL").properties)
             for p in (0, 1)]
    for p in pages:
        assert p.ecu_access_with_xcp and p.ecu_access_without_xcp
        assert p.xcp_read_access_with_ecu and p.xcp_read_access_without_ecu
    assert pages[0].xcp_write_access_with_ecu and pages[0].xcp_write_access_without_ecu
    assert not pages[1].xcp_write_access_with_ecu and not pages[1].xcp_write_access_without_ecu
    assert rig.error(Cmd.GET_PAGE_INFO, 0, 0, 2) == Err.PAGE_NOT_VALID
    assert rig.error(Cmd.GET_PAGE_INFO, 0, 1, 0) == Err.SEGMENT_NOT_VALID


def test_clear_daq_list_stops_the_list_and_empties_its_entries_but_keeps_the_allocation(rig):
    rig.ok(Cmd.FREE_DAQ)
    rig.ok(Cmd.ALLOC_DAQ, 0, 1, 0)
    rig.ok(Cmd.ALLOC_ODT, 0, 0, 0, 1)
    rig.ok(Cmd.ALLOC_ODT_ENTRY, 0, 0, 0, 0, 2)
    rig.ok(Cmd.SET_DAQ_PTR, 0, 0, 0, 0, 0)
    meas = rig.memory.meas_segment.base
    rig.ok(Cmd.WRITE_DAQ, 0xFF, 2, 0, *meas.to_bytes(4, "little"))
    rig.ok(Cmd.WRITE_DAQ, 0xFF, 2, 0, *(meas + 4).to_bytes(4, "little"))
    rig.ok(Cmd.SET_DAQ_LIST_MODE, 0x00, 0, 0, 0, 0, 1, 0)
    rig.ok(Cmd.START_STOP_DAQ_LIST, 1, 0, 0)
    assert rig.slave.daq.running and rig.slave.on_event(0, 0)
    rig.ok(Cmd.CLEAR_DAQ_LIST, 0, 0, 0)
    assert not rig.slave.daq.running and rig.slave.on_event(0, 0) == []
    entries = rig.slave.daq.lists[0].odts[0].entries
    assert len(entries) == 2 and all((e.address, e.size) == (0, 0) for e in entries)
    rig.ok(Cmd.SET_DAQ_PTR, 0, 0, 0, 0, 1)                 # the allocation is still there to be written again
    assert rig.error(Cmd.CLEAR_DAQ_LIST, 0, 1, 0) == Err.OUT_OF_RANGE


def _slave(**kwargs) -> XcpSlave:
    store = ParameterStore()
    return XcpSlave(MemoryMap(store.specs()), store, **kwargs)


def test_get_slave_id_answers_unconnected_with_the_command_can_id_by_echo_and_inverse_echo():
    slave = _slave(config=SlaveConfig(cmd_can_id=0x7E0))
    (echo,) = slave.command(bytes((Cmd.TRANSPORT_LAYER_CMD, 0xFF, *b"XCP", 0)), 0)
    assert echo[:4] == b"\xffXCP" and int.from_bytes(echo[4:8], "little") == 0x7E0
    (inverse,) = slave.command(bytes((Cmd.TRANSPORT_LAYER_CMD, 0xFF, *b"XCP", 1)), 0)
    assert inverse[1:4] == bytes(~b & 0xFF for b in b"XCP")
    assert slave.command(bytes((Cmd.GET_STATUS,)), 0) == [], "anything else still needs CONNECT"
    assert _slave().command(bytes((Cmd.TRANSPORT_LAYER_CMD, 0xFF, *b"XCP", 0)), 0) == []
    slave.command(bytes((Cmd.CONNECT, 0)), 0)
    assert slave.command(bytes((Cmd.TRANSPORT_LAYER_CMD, 0xFE, 0, 0)), 0) == [bytes((0xFE, Err.CMD_UNKNOWN))]


def test_get_id_type_4_offers_the_a2l_for_upload_byte_for_byte():
    text = ("ASAP2_VERSION 1 70\n" + "/* a line of the file */\n" * 40).encode()
    r = Rig()
    r.slave = XcpSlave(r.memory, r.store, a2l=lambda: text)
    r.connect()
    gid = T.GetIDResponse.parse(r.ok(Cmd.GET_ID, 4), byteOrder="INTEL")
    assert gid.mode == 0 and gid.length == len(text)      # mode 0: the master uploads it from the MTA
    out = b""
    while len(out) < len(text):
        out += r.ok(Cmd.UPLOAD, min(7, len(text) - len(out)))
    assert out == text
    assert r.error(Cmd.UPLOAD, 1) == Err.ACCESS_DENIED, "nothing past the file's end"
    bare = Rig()
    bare.connect()
    assert T.GetIDResponse.parse(bare.ok(Cmd.GET_ID, 4), byteOrder="INTEL").length == 0


def test_set_request_stores_page_0_as_the_master_sees_it_then_sends_ev_store_cal():
    stored = []
    r = Rig()
    r.slave = XcpSlave(r.memory, r.store, store_calibration=stored.append)
    r.connect()
    name = "allocation.ws_low_slope"
    assert r.download(r.address(name), F32.pack(0.0045)) == b"\xff"      # staged, not yet committed
    out = r.cmd(Cmd.SET_REQUEST, 0x01, 0, 0)
    assert out == [b"\xff", bytes((0xFD, 0x03))]
    assert len(stored) == 1 and stored[0][name] == 0.0045 and len(stored[0]) == len(r.store.specs())
    assert r.error(Cmd.SET_REQUEST, 0x02, 0, 0) == Err.OUT_OF_RANGE, "DAQ lists are not stored"
    bare = Rig()
    bare.connect()
    assert bare.error(Cmd.SET_REQUEST, 0x01, 0, 0) == Err.ACCESS_DENIED and "param-dir" in bare.slave.last_refusal


def _write_set(r, values: dict[str, float], begin=True, end=True) -> bytes | None:
    if begin:
        r.ok(Cmd.USER_CMD, UserCmd.BEGIN_DATA_SET)
    for name, value in values.items():
        assert r.download(r.address(name), F32.pack(value)) == b"\xff", (name, r.slave.last_refusal)
    return r.one(Cmd.USER_CMD, UserCmd.END_DATA_SET) if end else None


def test_a_data_set_through_a_state_the_rules_refuse_applies_whole(rig):
    before = rig.store.values()
    new = {START: before[END] + 2.0, END: before[END] + 5.0}    # start first: start > end in between
    assert rig.download(rig.address(START), F32.pack(new[START])) == bytes([0xFE, Err.OUT_OF_RANGE]), \
        "alone, the first write breaks the rule"
    assert _write_set(rig, new) == b"\xff"
    staged = rig.store.staged()
    assert set(staged) == set(new) and all(abs(staged[n] - v) < 1e-4 for n, v in new.items())
    version = rig.store.version
    result = rig.store.commit()
    assert result.applied and result.version == version + 1 and set(result.changed) == set(new)


def test_an_invalid_data_set_applies_nothing_and_says_which_rule(rig):
    before = rig.store.values()
    rig.ok(Cmd.USER_CMD, UserCmd.BEGIN_DATA_SET)
    assert rig.download(rig.address(START), F32.pack(before[END] + 1.0)) == b"\xff"
    assert rig.upload(rig.address(START), 4) == F32.pack(before[END] + 1.0), "page 0 shows the set being written"
    assert rig.store.staged() == {}
    assert rig.one(Cmd.USER_CMD, UserCmd.END_DATA_SET) == bytes([0xFE, Err.OUT_OF_RANGE])
    assert rig.store.staged() == {} and "must be below" in rig.slave.last_refusal
    assert rig.upload(rig.address(START), 4) == F32.pack(before[START])


def test_a_value_beyond_its_own_limits_is_refused_inside_a_data_set_at_once(rig):
    rig.ok(Cmd.USER_CMD, UserCmd.BEGIN_DATA_SET)
    assert rig.download(rig.address(START), F32.pack(1e6)) == bytes([0xFE, Err.OUT_OF_RANGE])
    assert rig.ok(Cmd.USER_CMD, UserCmd.END_DATA_SET) == b"" and rig.store.staged() == {}


def test_data_set_sequence_errors_abort_and_disconnect(rig):
    assert rig.error(Cmd.USER_CMD, UserCmd.END_DATA_SET) == Err.SEQUENCE
    rig.ok(Cmd.USER_CMD, UserCmd.BEGIN_DATA_SET)
    assert rig.error(Cmd.USER_CMD, UserCmd.BEGIN_DATA_SET) == Err.SEQUENCE
    _write_set(rig, {END: 30.0}, begin=False, end=False)
    rig.ok(Cmd.USER_CMD, UserCmd.ABORT_DATA_SET)
    assert rig.store.staged() == {}
    _write_set(rig, {END: 30.0}, end=False)
    rig.ok(Cmd.DISCONNECT)
    rig.connect()
    assert rig.error(Cmd.USER_CMD, UserCmd.END_DATA_SET) == Err.SEQUENCE and rig.store.staged() == {}
    assert rig.error(Cmd.USER_CMD, 0x7F) == Err.OUT_OF_RANGE


def test_checksum_of_page_0_covers_a_data_set_being_written(rig):
    size = rig.memory.cal_segment.size
    rig.ok(Cmd.USER_CMD, UserCmd.BEGIN_DATA_SET)
    _write_set(rig, {END: 30.0}, begin=False, end=False)
    rig.set_mta(CAL_BASE)
    crc = int.from_bytes(rig.ok(Cmd.BUILD_CHECKSUM, 0, 0, 0, *size.to_bytes(4, "little"))[3:7], "little")
    assert crc == zlib.crc32(rig.upload(CAL_BASE, size))


def test_writes_of_another_writer_while_the_ecu_runs_the_reference_page_survive_the_switch_back():
    changes = []
    r = Rig()
    r.slave = XcpSlave(r.memory, r.store, on_reference_change=changes.append)
    r.connect()
    mass, lam = "vehicle.mass_kg", "smc.reaching_gain_lambda_1ps"
    r.ok(Cmd.SET_CAL_PAGE, 0x01, 0, 1)                 # the ECU runs the reference page
    r.store.commit()
    assert r.download(r.address(mass), F32.pack(1900.0)) == b"\xff", "XCP calibrates the RAM page meanwhile"
    r.store.stage(lam, 12.5, source="dashboard")       # the dashboard changes a running value
    r.store.commit()
    r.ok(Cmd.SET_CAL_PAGE, 0x01, 0, 0)                 # back to RAM
    r.store.commit()
    running = r.store.values()
    assert running[mass] == 1900.0 and running[lam] == 12.5, "both writers' values run"
    assert changes == []
    r.ok(Cmd.COPY_CAL_PAGE, 0, 0, 0, 1)                # RAM -> reference: reported for the calibration log
    assert len(changes) == 1 and changes[0][mass] == (1830.0, 1900.0) and changes[0][lam] == (10.0, 12.5)
