"""Property tests of the pure slave: arbitrary, truncated and well-formed packets in any order never raise,
never stage a value the store would refuse, and keep the session state consistent."""

import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller_svc.params.store import ParameterStore
from controller_svc.xcp.core.memory import CAL_BASE, MEAS_BASE
from controller_svc.xcp.core.protocol import Cmd
from controller_svc.xcp.core.slave import XcpSlave
from tests.xcp.test_slave_core import Rig

COMMANDS = [int(c) for c in Cmd]
ADDRESSES = st.sampled_from([CAL_BASE, CAL_BASE + 2, CAL_BASE + 4 * 38, CAL_BASE + 4 * 73, MEAS_BASE, 0x30000, 0,
                              0xFFFFFFFC])


@st.composite
def packet(draw):
    kind = draw(st.integers(0, 9))
    if kind == 0:
        return draw(st.binary(min_size=0, max_size=8))                       # anything
    cmd = draw(st.sampled_from(COMMANDS))
    if kind in (1, 2):                                                       # a command with random bytes, any length
        return bytes([cmd]) + draw(st.binary(min_size=0, max_size=7))
    if kind == 3:
        return bytes([Cmd.SET_MTA, 0, 0, 0]) + draw(ADDRESSES).to_bytes(4, "little")
    if kind in (4, 5):
        n = draw(st.integers(1, 20))
        value = draw(st.one_of(st.floats(width=32, allow_nan=True), st.integers(-5, 300).map(float)))
        data = struct.pack("<f", value) + draw(st.binary(min_size=0, max_size=2))
        return bytes([draw(st.sampled_from([Cmd.DOWNLOAD, Cmd.DOWNLOAD_NEXT])), n]) + data[:6]
    if kind == 6:
        return bytes([Cmd.UPLOAD, draw(st.integers(0, 9))])
    if kind == 7:
        return bytes([Cmd.SET_CAL_PAGE, draw(st.sampled_from([1, 2, 3, 0x81, 0x83, 0])), draw(st.integers(0, 1)),
                      draw(st.integers(0, 2))])
    if kind == 8:
        return bytes([Cmd.COPY_CAL_PAGE, 0, draw(st.integers(0, 1)), 0, draw(st.integers(0, 1))])
    return bytes([Cmd.CONNECT, draw(st.integers(0, 2))])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(packet(), min_size=1, max_size=60), st.lists(st.booleans(), min_size=60, max_size=60))
def test_any_packet_sequence_keeps_the_slave_and_the_store_sound(packets, commits):
    r = Rig()
    r.connect()
    for i, p in enumerate(packets):
        out = r.slave.command(p, 0)
        assert isinstance(out, list) and all(isinstance(x, bytes) and 1 <= len(x) <= 8 for x in out)
        assert all(x[0] in (0xFE, 0xFF) for x in out)
        assert len(out) <= 1
        staged = r.store.staged()
        working = r.store.values()
        working.update(staged)
        ParameterStore.check_page(working)             # whatever the master sent, the next page is valid
        if commits[i % len(commits)]:
            assert r.store.commit().error is None
        r.slave.on_event(0, i * 10_000_000)
        assert isinstance(r.slave.connected, bool) and 0 <= r.slave.ecu_page <= 1 and 0 <= r.slave.xcp_page <= 1
        assert (r.slave._ram is not None) == (r.slave.ecu_page == 1)
    assert r.slave.stats.internal_errors == 0


def test_the_slave_answers_connect_after_any_garbage():
    r = Rig()
    slave: XcpSlave = r.slave
    for b in range(256):
        slave.command(bytes([b]) + bytes(7), 0)
        slave.command(bytes([b]), 0)
    assert r.one(Cmd.CONNECT, 0)[0] == 0xFF
    assert slave.stats.internal_errors == 0
