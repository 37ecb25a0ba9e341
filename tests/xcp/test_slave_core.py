"""The pure XCP slave core against the real parameter store, its responses parsed by pyxcp's own
packet definitions (an independent reading of the standard's layouts)."""

import struct

import pytest
from pyxcp import checksum as pyxcp_checksum
from pyxcp import types as T

from controller_svc.params.store import ParameterStore
from controller_svc.xcp.core.a2l import a2l_text
from controller_svc.xcp.core.memory import CAL_BASE, ID_BASE, MEAS_BASE, MemoryMap, f32_shortest
from controller_svc.xcp.core.protocol import Cmd, Err
from controller_svc.xcp.core.slave import XcpSlave

F32 = struct.Struct("<f")


class Rig:
    def __init__(self, store=None):
        self.store = store or ParameterStore()
        self.memory = MemoryMap(self.store.specs())
        size = self.memory.meas_segment.size
        self.slave = XcpSlave(self.memory, self.store, measurement=lambda: bytes(range(256))[:size])
        self.t_ns = 0

    def cmd(self, *packet: int) -> list[bytes]:
        return self.slave.command(bytes(packet), self.t_ns)

    def one(self, *packet: int) -> bytes:
        out = self.cmd(*packet)
        assert len(out) == 1, out
        return out[0]

    def ok(self, *packet: int) -> bytes:
        r = self.one(*packet)
        assert r[0] == 0xFF, f"{bytes(packet).hex(' ')} -> {r.hex(' ')}"
        return r[1:]

    def error(self, *packet: int) -> int:
        r = self.one(*packet)
        assert r[0] == 0xFE, f"{bytes(packet).hex(' ')} -> {r.hex(' ')}"
        return r[1]

    def connect(self) -> None:
        self.ok(Cmd.CONNECT, 0)

    def set_mta(self, address: int) -> None:
        self.ok(Cmd.SET_MTA, 0, 0, 0, *address.to_bytes(4, "little"))

    def upload(self, address: int, n: int) -> bytes:
        self.set_mta(address)
        out = b""
        while len(out) < n:
            out += self.ok(Cmd.UPLOAD, min(7, n - len(out)))
        return out

    def download(self, address: int, data: bytes) -> bytes:
        """Plain DOWNLOADs of at most 6 bytes, as a master without block mode sends them; the last response."""
        self.set_mta(address)
        last = b""
        for i in range(0, len(data), 6):
            chunk = data[i:i + 6]
            last = self.one(Cmd.DOWNLOAD, len(chunk), *chunk)
        return last

    def address(self, name: str) -> int:
        return self.memory.cal_by_name[name].address


@pytest.fixture
def rig():
    r = Rig()
    r.connect()
    return r


def test_connect_announces_intel_byte_granularity_8_byte_packets_and_the_optional_comm_mode(rig):
    resp = T.ConnectResponse.parse(rig.ok(Cmd.CONNECT, 0), byteOrder="INTEL")
    assert resp.commModeBasic.byteOrder == "INTEL"
    assert resp.commModeBasic.addressGranularity == "BYTE"
    assert resp.commModeBasic.optional and not resp.commModeBasic.slaveBlockMode
    assert (resp.maxCto, resp.maxDto) == (8, 8)
    assert resp.resource.calpag and resp.resource.daq and not resp.resource.pgm and not resp.resource.stim
    info = T.GetCommModeInfoResponse.parse(rig.ok(Cmd.GET_COMM_MODE_INFO), byteOrder="INTEL")
    assert info.commModeOptional.masterBlockMode and not info.commModeOptional.interleavedMode
    assert info.maxBs * 6 >= 8   # a float pair fits one block
    status = T.GetStatusResponse.parse(rig.ok(Cmd.GET_STATUS), byteOrder="INTEL")
    assert not status.sessionStatus.daqRunning


def test_a_disconnected_slave_answers_only_connect():
    r = Rig()
    assert r.cmd(Cmd.GET_STATUS) == [] and r.cmd(Cmd.SET_MTA, 0, 0, 0, 0, 0, 1, 0) == []
    r.connect()
    assert r.ok(Cmd.DISCONNECT) == b""
    assert r.cmd(Cmd.UPLOAD, 4) == []
    assert r.slave.stats.ignored == 3


def test_synch_answers_fe_00_and_unknown_commands_err_cmd_unknown(rig):
    assert rig.cmd(Cmd.SYNCH) == [bytes([0xFE, 0x00])]
    assert rig.error(Cmd.SHORT_DOWNLOAD, 1, 0, 0, 0, 0, 1, 0) == Err.CMD_UNKNOWN
    assert rig.error(Cmd.LEVEL_1_COMMAND, 0) == Err.CMD_UNKNOWN
    assert rig.error(Cmd.GET_SEED, 0, 0) == Err.CMD_UNKNOWN


def test_get_id_epk_is_the_a2l_epk_and_reads_at_the_mta(rig):
    resp = T.GetIDResponse.parse(rig.ok(Cmd.GET_ID, 5), byteOrder="INTEL")
    epk = rig.upload(rig.slave.mta, resp.length).decode()
    assert epk == rig.memory.epk
    a2l = a2l_text(rig.memory)
    assert f'EPK "{epk}"' in a2l and f"ADDR_EPK 0x{rig.memory.epk_address:X}" in a2l
    assert rig.upload(rig.memory.epk_address, len(epk)).decode() == epk
    assert T.GetIDResponse.parse(rig.ok(Cmd.GET_ID, 0x77), byteOrder="INTEL").length == 0   # not available


def test_every_parameter_uploads_as_the_store_declares_it(rig):
    page = rig.upload(CAL_BASE, rig.memory.cal_segment.size)
    values = rig.store.values()
    for spec in rig.store.specs():
        raw = page[4 * spec.index:4 * spec.index + 4]
        if spec.type == "float":
            assert raw == F32.pack(values[spec.name]), spec.name
        else:
            assert struct.unpack("<i", raw)[0] == values[spec.name], spec.name


def test_a_download_is_staged_visible_at_once_and_committed_with_source_xcp(rig):
    name = "smc.reaching_gain_lambda_1ps"
    assert rig.download(rig.address(name), F32.pack(12.5)) == b"\xff"
    assert rig.store.values()[name] == 10.0, "nothing applies before the cycle boundary"
    assert F32.unpack(rig.upload(rig.address(name), 4))[0] == 12.5, "the master reads back what it wrote"
    result = rig.store.commit()
    assert result.applied and result.changed == (name,)
    assert [(c.name, c.old, c.new, c.source) for c in result.changes] == [(name, 10.0, 12.5, "xcp")]
    assert rig.store.snapshot().smc.reaching_gain_lambda_1ps == 12.5


def test_a_float_split_over_two_downloads_is_never_committed_torn(rig):
    a, b = "vehicle.mass_kg", "vehicle.cog_to_front_axle_m"   # adjacent: 8 bytes, split 6 + 2
    data = F32.pack(1900.0) + F32.pack(1.45)
    rig.set_mta(rig.address(a))
    assert rig.one(Cmd.DOWNLOAD, 6, *data[:6]) == b"\xff"
    assert rig.store.staged() == {}, "a parameter half written is held back"
    assert not rig.store.commit().applied, "a cycle boundary between the two frames applies nothing"
    assert rig.one(Cmd.DOWNLOAD, 2, *data[6:]) == b"\xff"
    assert rig.store.staged() == {a: 1900.0, b: 1.45}
    assert rig.store.commit().changed == (a, b)


def test_a_master_block_is_atomic_and_its_frames_get_no_answer_until_the_last(rig):
    names = ["vehicle.mass_kg", "vehicle.cog_to_front_axle_m", "vehicle.cog_to_rear_axle_m"]
    data = F32.pack(1900.0) + F32.pack(1.45) + F32.pack(1.7)
    rig.set_mta(rig.address(names[0]))
    assert rig.cmd(Cmd.DOWNLOAD, 12, *data[:6]) == []
    assert not rig.store.commit().applied
    assert rig.cmd(Cmd.DOWNLOAD_NEXT, 6, *data[6:]) == [b"\xff"]
    assert rig.store.commit().changed == tuple(names)
    # pyxcp 0.29 ends a block of one full frame plus a remainder with DOWNLOAD instead of DOWNLOAD_NEXT
    rig.set_mta(rig.address(names[0]))
    assert rig.cmd(Cmd.DOWNLOAD, 8, *F32.pack(2000.0), *F32.pack(1.5)[:2]) == []
    assert rig.cmd(Cmd.DOWNLOAD, 2, *F32.pack(1.5)[2:]) == [b"\xff"]
    assert rig.store.staged() == {names[0]: 2000.0, names[1]: 1.5}


def test_a_broken_block_applies_nothing(rig):
    rig.set_mta(rig.address("vehicle.mass_kg"))
    assert rig.cmd(Cmd.DOWNLOAD, 12, *F32.pack(1900.0), 0, 0) == []
    assert rig.error(Cmd.DOWNLOAD_NEXT, 5, 1, 2, 3, 4, 5) == Err.SEQUENCE   # the slave expected 6
    assert rig.error(Cmd.DOWNLOAD_NEXT, 6, 1, 2, 3, 4, 5, 6) == Err.SEQUENCE   # no block open any more
    assert rig.cmd(Cmd.DOWNLOAD, 12, *F32.pack(1900.0), 0, 0) == []
    rig.ok(Cmd.GET_STATUS)                                                     # another command breaks it
    assert rig.store.staged() == {} and rig.slave.stats.blocks_aborted == 2


def test_limits_are_the_stores_and_a_refused_transfer_stages_nothing(rig):
    lam, eps = "smc.reaching_gain_lambda_1ps", "smc.switching_gain_epsilon_1ps"
    assert rig.memory.cal_by_name[eps].address == rig.address(lam) + 4
    for bad, why in ((150.0, "150.0 is out of range [0.0, 99.0] 1/s"), (-1.0, "out of range"),
                     (float("nan"), "not finite"), (float("inf"), "not finite")):
        assert rig.download(rig.address(lam), F32.pack(bad)) == bytes([0xFE, Err.OUT_OF_RANGE])
        assert lam in rig.slave.last_refusal and why in rig.slave.last_refusal
    # one value out of range in a block refuses the block
    rig.set_mta(rig.address(lam))
    assert rig.cmd(Cmd.DOWNLOAD, 8, *F32.pack(20.0), *F32.pack(80.0)[:2]) == []
    assert rig.cmd(Cmd.DOWNLOAD_NEXT, 2, *F32.pack(80.0)[2:]) == [bytes([0xFE, Err.OUT_OF_RANGE])]
    assert "switching_gain_epsilon_1ps" in rig.slave.last_refusal
    assert rig.store.staged() == {} and rig.store.values()[lam] == 10.0
    # an int parameter: range and type as the store declares (int32)
    iters = "allocation.osqp_max_iter"
    assert rig.download(rig.address(iters), struct.pack("<i", 5)) == bytes([0xFE, Err.OUT_OF_RANGE])
    assert rig.download(rig.address(iters), struct.pack("<i", 500)) == b"\xff"
    assert rig.store.staged() == {iters: 500} and isinstance(rig.store.staged()[iters], int)


def test_cross_field_rules_refuse_like_the_dashboard(rig):
    start = "steering_ratio.transition_start_speed_mps"
    end = rig.store.values()["steering_ratio.transition_end_speed_mps"]
    assert rig.download(rig.address(start), F32.pack(end + 1.0)) == bytes([0xFE, Err.OUT_OF_RANGE])
    assert "must be below" in rig.slave.last_refusal and rig.store.staged() == {}


def test_writes_outside_calibration_memory_or_to_the_reference_page_are_refused(rig):
    for address in (MEAS_BASE, ID_BASE, 0x0, CAL_BASE - 1, CAL_BASE + rig.memory.cal_segment.size - 2):
        assert rig.download(address, b"\0\0\0\0") == bytes([0xFE, Err.ACCESS_DENIED]), hex(address)
    rig.ok(Cmd.SET_CAL_PAGE, 0x02, 0, 1)                       # the XCP driver accesses the reference page
    assert rig.download(CAL_BASE, F32.pack(1900.0)) == bytes([0xFE, Err.WRITE_PROTECTED])
    assert rig.store.staged() == {}
    assert rig.upload(MEAS_BASE, 4) == bytes(range(4)), "the measurement area reads"
    rig.set_mta(0x0)
    assert rig.error(Cmd.UPLOAD, 4) == Err.ACCESS_DENIED


def test_float32_writes_land_as_the_decimal_the_tool_showed_and_unchanged_bytes_change_nothing(rig):
    name = "allocation.ws_low_slope"       # 0.004: not a float32
    assert rig.download(rig.address(name), rig.upload(rig.address(name), 4)) == b"\xff"
    assert rig.store.staged() == {}, "writing back the bytes it has keeps the exact value"
    assert rig.download(rig.address(name), F32.pack(0.0045)) == b"\xff"
    assert rig.store.staged() == {name: 0.0045}
    assert f32_shortest(F32.unpack(F32.pack(0.15))[0]) == 0.15
    # a limit that is no float32 (30 deg in rad): its nearest float32 is accepted as the limit itself
    lim = "limits.front_steer_limit_rad"
    upper = ParameterStore.spec(lim).max
    assert F32.unpack(F32.pack(upper))[0] > upper
    assert rig.download(rig.address(lim), F32.pack(0.4)) == b"\xff"
    rig.store.commit()
    assert rig.download(rig.address(lim), F32.pack(upper)) == b"\xff"
    assert rig.store.staged() == {lim: upper}
    assert rig.download(rig.address(lim), F32.pack(0.5236)) == bytes([0xFE, Err.OUT_OF_RANGE])   # beyond it


def test_cal_pages_ecu_runs_reference_ram_kept_aside_and_copies(rig):
    lam = "smc.reaching_gain_lambda_1ps"
    rig.download(rig.address(lam), F32.pack(20.0))
    rig.store.commit()
    assert rig.store.values("reference")[lam] == 10.0
    assert rig.ok(Cmd.GET_CAL_PAGE, 0x01, 0)[-1] == 0
    rig.ok(Cmd.SET_CAL_PAGE, 0x01, 0, 1)                       # the controller runs the reference page
    assert rig.ok(Cmd.GET_CAL_PAGE, 0x01, 0)[-1] == 1 and rig.ok(Cmd.GET_CAL_PAGE, 0x02, 0)[-1] == 0
    result = rig.store.commit()
    assert [(c.name, c.old, c.new, c.op) for c in result.changes] == [(lam, 20.0, 10.0, "set_cal_page")]
    assert rig.store.snapshot().smc.reaching_gain_lambda_1ps == 10.0
    assert F32.unpack(rig.upload(rig.address(lam), 4))[0] == 20.0, "the RAM page keeps the calibration"
    rig.download(rig.address(lam), F32.pack(30.0))             # calibrate RAM offline
    assert not rig.store.commit().applied and rig.store.values()[lam] == 10.0
    rig.ok(Cmd.SET_CAL_PAGE, 0x01, 0, 0)                       # back: the RAM page runs again
    rig.store.commit()
    assert rig.store.values()[lam] == 30.0
    rig.ok(Cmd.COPY_CAL_PAGE, 0, 0, 0, 1)                      # RAM -> reference
    assert rig.store.values("reference")[lam] == 30.0
    rig.download(rig.address(lam), F32.pack(40.0))
    rig.store.commit()
    rig.ok(Cmd.COPY_CAL_PAGE, 0, 1, 0, 0)                      # reference -> RAM, at the next boundary
    assert rig.store.commit().changes[0].op == "copy_reference_to_working"
    assert rig.store.values()[lam] == 30.0
    assert rig.error(Cmd.SET_CAL_PAGE, 0x01, 0, 2) == Err.PAGE_NOT_VALID
    assert rig.error(Cmd.SET_CAL_PAGE, 0x01, 3, 0) == Err.SEGMENT_NOT_VALID
    assert rig.error(Cmd.SET_CAL_PAGE, 0x40, 0, 0) == Err.MODE_NOT_VALID
    assert rig.error(Cmd.COPY_CAL_PAGE, 0, 0, 1, 1) == Err.SEGMENT_NOT_VALID


def test_build_checksum_matches_pyxcps_crc32_over_the_uploaded_bytes(rig):
    size = rig.memory.cal_segment.size
    rig.set_mta(CAL_BASE)
    cs = T.BuildChecksumResponse.parse(rig.ok(Cmd.BUILD_CHECKSUM, 0, 0, 0, *size.to_bytes(4, "little")),
                                       byteOrder="INTEL")
    assert cs.checksumType == "XCP_CRC_32"
    assert cs.checksum == pyxcp_checksum.check(rig.upload(CAL_BASE, size), "XCP_CRC_32")
    rig.set_mta(CAL_BASE)
    assert rig.error(Cmd.BUILD_CHECKSUM, 0, 0, 0, *(size + 1).to_bytes(4, "little")) == Err.ACCESS_DENIED


def _all_commands():
    return sorted(int(c) for c in Cmd)


def test_every_truncated_command_answers_an_error_or_nothing_and_never_raises(rig):
    full = {Cmd.SET_MTA: 8, Cmd.SHORT_UPLOAD: 8, Cmd.BUILD_CHECKSUM: 8, Cmd.WRITE_DAQ: 8, Cmd.SET_DAQ_LIST_MODE: 8,
            Cmd.DOWNLOAD: 2, Cmd.UPLOAD: 2, Cmd.GET_ID: 2, Cmd.SET_CAL_PAGE: 4, Cmd.GET_CAL_PAGE: 3,
            Cmd.COPY_CAL_PAGE: 5, Cmd.ALLOC_DAQ: 4, Cmd.ALLOC_ODT: 5, Cmd.ALLOC_ODT_ENTRY: 6, Cmd.SET_DAQ_PTR: 6,
            Cmd.START_STOP_DAQ_LIST: 4, Cmd.START_STOP_SYNCH: 2, Cmd.GET_DAQ_EVENT_INFO: 4,
            Cmd.GET_DAQ_LIST_MODE: 4}
    for cmd, length in full.items():
        for cut in range(1, length):
            rig.connect()
            out = rig.cmd(cmd, *([0] * (cut - 1)))
            assert out and out[0][0] == 0xFE and out[0][1] == Err.CMD_SYNTAX, (cmd.name, cut, out)
    for cmd in _all_commands():
        rig.connect()
        for packet in (bytes([cmd]), bytes([cmd]) + b"\xff" * 7, bytes([cmd]) + bytes(7)):
            out = rig.slave.command(packet, 0)
            assert all(p[0] in (0xFE, 0xFF) for p in out)
    assert rig.slave.stats.internal_errors == 0


def test_the_readme_lists_exactly_the_commands_the_slave_serves(rig):
    """README's XCP section: the "Served" list is the slave's command table, and no served command is also
    listed as not implemented."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    served = re.search(r"^- Served: (.*?)\n- Not implemented: (.*?)\n\n", text, re.M | re.S)
    assert served, "README's XCP section has no Served / Not implemented lists"
    listed = set(re.findall(r"`([A-Z_]+)`", served.group(1)))
    missing = set(re.findall(r"`([A-Z_]+)`(?! type)", served.group(2)))   # "`GET_ID` type 4": one type of it
    handled = {Cmd(code).name for code in rig.slave._handlers}
    assert listed == handled, (sorted(listed - handled), sorted(handled - listed))
    assert not (missing & handled), sorted(missing & handled)
    assert missing <= {c.name for c in Cmd}, sorted(missing - {c.name for c in Cmd})


def test_the_a2l_announces_exactly_the_optional_commands_the_slave_serves(rig):
    from controller_svc.xcp.core.a2l import OPTIONAL_COMMANDS

    mandatory = {Cmd.CONNECT, Cmd.DISCONNECT, Cmd.GET_STATUS, Cmd.SYNCH}
    assert set(OPTIONAL_COMMANDS) == set(rig.slave._handlers) - mandatory
