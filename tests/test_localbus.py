"""The local bus (hil.localbus): CAN bus semantics over the Unix-socket broker, its limits and its errors."""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import threading
import time

import can
import pytest

from hil import localbus
from hil.bus import BusConfig, BusError, LocalBrokerProcess, ensure_broker, open_bus, send_burst


@pytest.fixture
def channel(tmp_path):
    return str(tmp_path / "bus.sock")


@pytest.fixture
def broker(channel):
    """A broker on a thread of this process, so a test can read its counters."""
    b = localbus.Broker(channel, max_backlog_frames=64)
    ready = threading.Event()
    t = threading.Thread(target=b.serve_forever, kwargs={"ready": ready.set}, daemon=True)
    t.start()
    ready.wait(5)
    yield b
    b.stop()
    t.join(5)
    assert not t.is_alive()


def frame(i: int, **kw) -> can.Message:
    return can.Message(arbitration_id=0x100 + (i % 0x600), data=struct.pack(">IHH", i, i & 0xFFFF, 0xBEEF),
                       is_extended_id=False, **kw)


def recv_all(bus: can.BusABC, n: int, timeout_s: float = 10.0) -> list[can.Message]:
    out, deadline = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        msg = bus.recv(0.2)
        if msg is not None:
            out.append(msg)
    return out


def seq(msg: can.Message) -> int:
    return struct.unpack(">I", bytes(msg.data[:4]))[0]


def test_a_frame_reaches_every_other_client_in_order_and_never_its_sender(broker, channel):
    a, b, c = (localbus.LocalBus(channel) for _ in range(3))
    try:
        for i in range(500):
            a.send(frame(i))
        for rx in (b, c):
            got = recv_all(rx, 500)
            assert [seq(m) for m in got] == list(range(500))
            assert [m.arbitration_id for m in got] == [0x100 + i for i in range(500)]
        assert a.recv(0.1) is None
        b.send(frame(7))
        assert seq(a.recv(2)) == 7 and seq(c.recv(2)) == 7
        assert b.recv(0.1) is None
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_flags_lengths_and_ids_survive_the_record_format(broker, channel):
    tx, rx = localbus.LocalBus(channel), localbus.LocalBus(channel)
    sent = [
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02\x03", is_extended_id=True),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=6, is_extended_id=False),
        can.Message(arbitration_id=0x0, data=bytes(range(8)), is_extended_id=False),
    ]
    try:
        for m in sent:
            tx.send(m)
        got = recv_all(rx, len(sent))
        for want, have in zip(sent, got, strict=True):
            assert have.arbitration_id == want.arbitration_id
            assert have.is_extended_id == want.is_extended_id
            assert have.is_remote_frame == want.is_remote_frame
            assert have.dlc == want.dlc
            assert bytes(have.data) == (b"" if want.is_remote_frame else bytes(want.data))
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_bus_receives_everything_sent_after_its_constructor_returns(broker, channel):
    tx = localbus.LocalBus(channel)
    try:
        for i in range(30):
            rx = localbus.LocalBus(channel)
            tx.send(frame(i))   # at once: the greeting guarantees the broker already relays to rx
            msg = rx.recv(2)
            rx.shutdown()
            assert msg is not None and seq(msg) == i
    finally:
        tx.shutdown()


def test_a_burst_arrives_as_the_same_frames_in_the_same_order(broker, channel):
    tx, rx = localbus.LocalBus(channel), localbus.LocalBus(channel)
    try:
        send_burst(tx, [frame(i) for i in range(11)])
        for i in range(11, 22):
            tx.send(frame(i))
        assert [seq(m) for m in recv_all(rx, 22)] == list(range(22))
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_record_split_across_writes_is_relayed_whole(broker, channel):
    rx = localbus.LocalBus(channel)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        raw.connect(channel)
        assert raw.recv(16) == localbus.HELLO
        record = localbus.pack(frame(42))
        raw.sendall(record[:5])
        time.sleep(0.05)
        assert rx.recv(0.05) is None
        raw.sendall(record[5:] + localbus.pack(frame(43)))
        assert [seq(m) for m in recv_all(rx, 2)] == [42, 43]
    finally:
        raw.close()
        rx.shutdown()


def test_a_reader_that_falls_behind_loses_frames_counted_without_stalling_the_bus(broker, channel):
    tx, fast, slow = (localbus.LocalBus(channel) for _ in range(3))
    n = 40_000   # more than the kernel socket buffer and the 64-frame backlog hold
    got_fast: list[can.Message] = []
    reader = threading.Thread(target=lambda: got_fast.extend(recv_all(fast, n, 60)))
    reader.start()
    try:
        for i in range(n):
            tx.send(frame(i))
        reader.join(60)
        assert [seq(m) for m in got_fast] == list(range(n)), "the reading client lost or reordered frames"
        deadline = time.monotonic() + 5
        while broker.frames_relayed < n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert broker.dropped > 0
        got_slow = []
        while (m := slow.recv(0.3)) is not None:
            got_slow.append(seq(m))
        assert got_slow == list(range(len(got_slow))), "a slow reader keeps a gap-free prefix"
        assert len(got_slow) + broker.dropped == n
    finally:
        for bus in (tx, fast, slow):
            bus.shutdown()


def test_bad_input_is_refused_with_a_reason(broker, channel, tmp_path):
    bus = localbus.LocalBus(channel)
    try:
        with pytest.raises(can.CanOperationError, match="CAN FD"):
            bus.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
        with pytest.raises(can.CanOperationError, match="11 bits"):
            bus.send(can.Message(arbitration_id=0x800, data=b"", is_extended_id=False))
    finally:
        bus.shutdown()
    with pytest.raises(can.CanInitializationError, match="hil bus up --bus local"):
        localbus.LocalBus(str(tmp_path / "nobody.sock"))
    with pytest.raises(BusError, match="no local bus broker"):
        open_bus(BusConfig(backend="local", channel=str(tmp_path / "nobody.sock"), autostart_hub=False))
    with pytest.raises(BusError, match="must be a name"):
        open_bus(BusConfig(backend="local", channel="bad name!"))
    other = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    path = tmp_path / "other.sock"
    other.bind(str(path))
    other.listen(1)
    try:
        def greet_wrongly():
            conn, _ = other.accept()
            conn.sendall(b"HTTP/1.1 400 Bad\r\n")
            conn.close()

        threading.Thread(target=greet_wrongly, daemon=True).start()
        with pytest.raises(can.CanInitializationError, match="not a local bus broker"):
            localbus.LocalBus(str(path))
    finally:
        other.close()


def test_a_second_broker_on_the_same_socket_is_refused(broker, channel):
    with pytest.raises(OSError, match="already answers"):
        localbus.Broker(channel)
    assert localbus.broker_reachable(channel)


def test_a_stale_socket_file_is_replaced(tmp_path):
    path = tmp_path / "stale.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))
    dead.close()   # the file stays, nobody listens
    assert path.exists() and not localbus.broker_reachable(str(path))
    proc = LocalBrokerProcess(str(path))
    try:
        assert localbus.broker_reachable(str(path))
    finally:
        proc.close()
    assert not path.exists()


def test_a_started_broker_stops_when_its_starter_goes_and_leaves_no_socket(tmp_path):
    path = tmp_path / "life.sock"
    handle = ensure_broker(BusConfig(backend="local", channel=str(path)))
    assert handle is not None and localbus.broker_reachable(str(path))
    assert ensure_broker(BusConfig(backend="local", channel=str(path))) is None   # one answers: none started
    handle.proc.stdin.close()   # what the kernel does when the starter dies
    assert handle.proc.wait(10) == 0
    assert not path.exists()
    handle.close()


def test_the_socket_is_private_and_nothing_listens_on_the_network(tmp_path):
    path = tmp_path / "priv.sock"
    proc = LocalBrokerProcess(str(path))
    try:
        assert (path.stat().st_mode & 0o777) == 0o600
        out = subprocess.run(["ss", "-Hltunp"], capture_output=True, text=True).stdout
        assert f"pid={proc.pid}," not in out
    finally:
        proc.close()


def test_python_can_finds_the_interface_by_name(broker, channel):
    a = can.Bus(interface="hil_local", channel=channel)
    b = can.Bus(interface="hil_local", channel=channel)
    try:
        a.send(frame(5))
        assert seq(b.recv(2)) == 5
    finally:
        a.shutdown()
        b.shutdown()


def test_hil_bus_up_runs_the_local_broker_and_stops_on_sigterm(tmp_path):
    path = tmp_path / "cli.sock"
    proc = subprocess.Popen([sys.executable, "-m", "hil_cli", "bus", "up", "--bus", "local", "--channel", str(path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not localbus.broker_reachable(str(path)):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
    finally:
        proc.terminate()
        proc.wait(10)
    assert proc.returncode == 0
    assert not path.exists()
    assert os.path.basename(localbus.socket_path("vcan0")) == "can-vcan0.sock"


def test_a_spinning_receiver_gets_frames_during_and_after_its_spin_and_still_times_out(broker, channel):
    tx, rx = localbus.LocalBus(channel), localbus.LocalBus(channel, receive_spin_s=0.02)
    try:
        t0 = time.monotonic()
        assert rx.recv(0.1) is None
        assert time.monotonic() - t0 >= 0.09   # the spin counts against the timeout, it does not shorten it
        for delay, i in ((0.005, 1), (0.05, 2)):   # inside the 20 ms spin, then after it (blocking)
            threading.Timer(delay, tx.send, args=(frame(i),)).start()
            msg = rx.recv(2)
            assert msg is not None and seq(msg) == i
    finally:
        tx.shutdown()
        rx.shutdown()
    with pytest.raises(ValueError, match="receive_spin_s"):
        localbus.LocalBus(channel, receive_spin_s=1.0)
    with pytest.raises(ValueError, match="receive_spin_us"):
        BusConfig(backend="local", receive_spin_us=-1)
