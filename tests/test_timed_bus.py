"""The timed local bus: broker processes running the bit-timed classic CAN bus, their clients, their control socket.

Times are the broker's model times, so they are checked exactly: a frame's end-of-frame time minus the one before
it, back to back, is the frame's length in bit times, computed here from ISO 11898-1 (bit stream, CRC-15,
stuffing) without the project's code. Error frames are checked against linux/can/error.h's numbers, written out
here. Waits are handshakes (the broker's `nodes` or a frame's arrival); a guard timeout only ends a test that
hangs.
"""

from __future__ import annotations

import errno
import itertools
import json
import sys
import time

import can
import pytest

from hil import busctl, localbus, supervise
from hil.bus import BusConfig, BusError, open_bus, send_burst
from tests.conftest import scaled

SLOW_BPS = 1000          # 1 ms a bit: a frame lasts over 50 ms, long enough to queue others behind it
BIT_NS = 1_000_000_000 // SLOW_BPS
# linux/can/error.h
ERR_FLAG, ERR_CRTL, ERR_PROT, ERR_BUSOFF, ERR_BUSERROR, ERR_RESTARTED, ERR_CNT = (
    0x2000_0000, 0x004, 0x008, 0x040, 0x080, 0x100, 0x200)
PROT_BIT, PROT_STUFF, PROT_TX = 0x01, 0x04, 0x80
CRTL_TX_WARNING, CRTL_TX_PASSIVE, CRTL_ACTIVE = 0x08, 0x20, 0x40


# ------------------------------------------------------------------------------------ an independent CAN frame
def crc15(bits: list[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def wire_bits(can_id: int, data: bytes) -> int:
    """Bit times of an 11-bit-ID data frame from SOF to the end of the intermission."""
    bits = [0] + [(can_id >> i) & 1 for i in range(10, -1, -1)] + [0, 0, 0]          # SOF, ID, RTR, IDE, r0
    bits += [(len(data) >> i) & 1 for i in range(3, -1, -1)]
    bits += [(byte >> i) & 1 for byte in data for i in range(7, -1, -1)]
    crc = crc15(bits)
    bits += [(crc >> i) & 1 for i in range(14, -1, -1)]
    stuffed, last, run = 0, None, 0
    for b in bits:
        run = run + 1 if b == last else 1
        last = b
        if run == 5:                  # a stuff bit of the other value, which opens the next run
            stuffed += 1
            last, run = 1 - b, 1
    return len(bits) + stuffed + 3 + 7 + 3   # CRC delimiter, ACK slot and delimiter; EOF; intermission


def test_the_independent_length_agrees_with_a_hand_count_and_the_bounds():
    # ID 0, no data: 34 dominant bits from SOF to the CRC (the CRC of zeros is 0), a stuff bit after every 5 of
    # them (6), then 13: 53. docs/design.md §3: 47 + 8n bits unstuffed, at most 55 + 10n.
    assert wire_bits(0x000, b"") == 34 + 6 + 13
    assert all(47 + 8 * n <= wire_bits(i, bytes([v] * n)) <= 55 + 10 * n
               for n in range(9) for i in (0x000, 0x2AA, 0x7F0) for v in (0x00, 0xAA, 0xFF))


# ------------------------------------------------------------------------------------------------ helpers
def msg(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def recv_frames(bus: can.BusABC, n: int, *, errors: bool = False, timeout_s: float = 20.0) -> list[can.Message]:
    """The next `n` frames (error frames among them only with `errors`)."""
    out, deadline = [], time.monotonic() + scaled(timeout_s)
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(0.2)
        if m is not None and (errors or not m.is_error_frame):
            out.append(m)
    assert len(out) == n, f"{len(out)} of {n} frames came"
    return out


def wait_nodes(channel: str, check, timeout_s: float = 20.0) -> dict[str, dict]:
    """Ask the broker for its nodes until `check(nodes by name)` holds."""
    deadline = time.monotonic() + scaled(timeout_s)
    while True:
        nodes = {row["name"]: row for row in busctl.nodes(channel)}
        if check(nodes):
            return nodes
        assert time.monotonic() < deadline, f"the bus never got there: {nodes}"
        time.sleep(0.002)


def blocked_round(channel: str, blocker, send, want: dict[str, int], listeners: dict) -> tuple[bool, dict]:
    """The blocker's 8-byte frame on the wire, then `send()` queues frames behind it; returns whether they were
    all queued while the blocker's frame was still on the wire (else the machine stalled: the round is void), and
    the frames each of `listeners` (bus: how many) then received, error frames apart."""
    blocker.send(msg(0x7F0, bytes([0xA5] * 8)))
    wait_nodes(channel, lambda ns: ns["blocker"]["queued"] == 1)
    send()
    nodes = wait_nodes(channel, lambda ns: ns["blocker"]["tx_frames"] > 0
                       or all(ns[k]["queued"] == v for k, v in want.items()))
    ok = nodes["blocker"]["tx_frames"] == 0
    got = {bus: recv_frames(bus, n) for bus, n in listeners.items()}
    wait_nodes(channel, lambda ns: all(row["queued"] == 0 for row in ns.values()))
    blocker.recv(0)   # takes in its confirmation: it is the only one in flight
    return ok, got


def gaps_ns(frames: list[can.Message]) -> list[int]:
    return [later.wire_ns - earlier.wire_ns for earlier, later in itertools.pairwise(frames)]


# ------------------------------------------------------------------------------------------------- the tests
def test_three_nodes_queued_at_once_go_lowest_id_first_back_to_back(start_broker, buses):
    ch = start_broker(SLOW_BPS)
    blocker, rx = buses(ch, "blocker"), buses(ch, "rx")
    a, b, c = buses(ch, "a"), buses(ch, "b"), buses(ch, "c", receive_own_messages=True)
    frames = {a: (0x300, bytes([0x11, 0x22, 0x33])), b: (0x100, bytes(range(8))), c: (0x200, b"\x00\x00")}
    for _ in range(5):
        ok, got = blocked_round(ch, blocker, lambda: [bus.send(msg(*f)) for bus, f in frames.items()],
                                {"a": 1, "b": 1, "c": 1}, {rx: 4, a: 3, b: 3, c: 4})
        if ok:
            break
    else:
        pytest.fail("the machine never let three frames queue within a 0.1 s frame")
    order = sorted(frames.values())
    assert [(m.arbitration_id, bytes(m.data)) for m in got[rx][1:]] == order
    assert gaps_ns(got[rx]) == [wire_bits(i, d) * BIT_NS for i, d in order]
    # Every node saw the frames in that order at the same times; c, which asked, got its own back as not received.
    stamps = {m.arbitration_id: m.wire_ns for m in got[rx]}
    assert [m.arbitration_id for m in got[a]] == [0x7F0, 0x100, 0x200]
    assert [m.arbitration_id for m in got[b]] == [0x7F0, 0x200, 0x300]
    assert [(m.arbitration_id, m.is_rx) for m in got[c]] == [(0x7F0, True), (0x100, True), (0x200, False),
                                                             (0x300, True)]
    assert all(m.wire_ns == stamps[m.arbitration_id] for bus in (a, b, c) for m in got[bus])
    assert all(bus.inflight == 0 for bus in (a, b, c))


def test_a_nodes_own_fifo_holds_its_urgent_frame_behind_its_slow_one(start_broker, buses):
    ch = start_broker(SLOW_BPS)
    blocker, rx, a, b = (buses(ch, n) for n in ("blocker", "rx", "a", "b"))
    slow, urgent, other = (0x300, bytes([0xFF] * 8)), (0x050, bytes([0x01] * 4)), (0x100, bytes([0x80]))

    def send():
        a.send_burst([msg(*slow), msg(*urgent)])   # queued in this order in a's FIFO
        b.send(msg(*other))

    for _ in range(5):
        ok, got = blocked_round(ch, blocker, send, {"a": 2, "b": 1}, {rx: 4})
        if ok:
            break
    else:
        pytest.fail("the machine never let the frames queue within a 0.1 s frame")
    # b's 0x100 beats a's head 0x300; a's 0x050, the most urgent of all, waits behind a's own 0x300.
    assert [m.arbitration_id for m in got[rx][1:]] == [0x100, 0x300, 0x050]
    assert gaps_ns(got[rx]) == [wire_bits(*f) * BIT_NS for f in (other, slow, urgent)]


def test_a_flooding_client_gets_enobufs_counted_and_loses_nothing_it_was_not_told_of(start_broker, buses):
    ch = start_broker(SLOW_BPS, tx_queue_frames=2)
    rx, flood = buses(ch, "rx"), buses(ch, "flood")
    sent = 0
    with pytest.raises(can.CanOperationError) as exc:
        for i in range(100):
            flood.send(msg(0x123, bytes([i])))
            sent += 1
    assert exc.value.error_code == errno.ENOBUFS
    assert flood.enobufs == 1 and flood.inflight == 3     # 2 queued behind the one in the controller
    with pytest.raises(localbus.TxQueueFull) as full:
        flood.send_burst([msg(0x124, bytes([i])) for i in range(4)])
    assert full.value.error_code == errno.ENOBUFS and full.value.refused >= 1
    assert flood.enobufs == 1 + full.value.refused
    refused = send_burst(flood, [msg(0x125, bytes([i])) for i in range(5)])   # the services' helper: counted
    assert refused >= 1 and flood.enobufs == 1 + full.value.refused + refused
    # Every frame not refused arrives, in order, and no refused one does.
    want = ([(0x123, i) for i in range(sent)] + [(0x124, i) for i in range(4 - full.value.refused)]
            + [(0x125, i) for i in range(5 - refused)])
    assert [(m.arbitration_id, m.data[0]) for m in recv_frames(rx, len(want))] == want
    deadline = time.monotonic() + scaled(20)
    while flood.inflight and time.monotonic() < deadline:
        flood.recv(0.05)   # takes in the confirmations
    assert flood.inflight == 0 and rx.recv(0.05) is None
    assert busctl.node(ch, "flood")["enobufs"] == 0, "the client never overran the model's queue"
    flood.send(msg(0x126, b"\x01"))   # room again
    assert recv_frames(rx, 1)[0].arbitration_id == 0x126


def test_an_error_injected_through_the_control_socket_reaches_a_python_can_client(start_broker, buses):
    ch = start_broker(500_000)
    sender = buses(ch, "sender")
    plain = can.Bus(interface="hil_local", channel=ch)   # python-can's own way in
    try:
        reply = busctl.fault(ch, "corrupt", ids=["STEER_CMD"], count=1)
        steer_id = reply["ids"][0]
        sender.send(msg(steer_id, bytes(8)))
        err, frame = recv_frames(plain, 2, errors=True)
        assert err.is_error_frame and err.arbitration_id & (ERR_PROT | ERR_BUSERROR | ERR_CNT) == \
            ERR_PROT | ERR_BUSERROR | ERR_CNT
        assert err.data[2] == PROT_STUFF and (err.data[6], err.data[7]) == (0, 1)   # a receiver: REC + 1
        assert not frame.is_error_frame and frame.arbitration_id == steer_id   # sent again, received once
        own = recv_frames(sender, 1, errors=True)[0]
        assert own.is_error_frame and own.data[2] == PROT_BIT | PROT_TX and own.data[6] == 8   # TEC + 8
        assert (plain.rec, sender.tec) == (1, 8)
        assert plain.recv(0.3) is None   # nothing more: the rule's one count is spent
    finally:
        plain.shutdown()


def test_a_node_driven_bus_off_shows_in_nodes_and_recovers_after_a_restart(start_broker, buses):
    ch = start_broker(500_000, restart_ms=0)
    victim, rx = buses(ch, "victim"), buses(ch, "rx")
    with pytest.raises(busctl.BusCtlError, match="unknown node 'nobody'; the bus's nodes: rx, victim"):
        busctl.fault(ch, "bus_off", node="nobody")
    with pytest.raises(busctl.BusCtlError, match="is active: only a bus-off node restarts"):
        busctl.restart(ch, "victim")
    busctl.fault(ch, "bus_off", node="victim")
    victim.send(msg(0x321, b"\x01"))
    nodes = wait_nodes(ch, lambda ns: ns["victim"]["state"] == "bus_off")
    assert nodes["victim"]["tec"] > 255 and nodes["rx"]["state"] == "active"
    # The victim's error frames: warning at 96, passive at 128, bus-off; its flushed frame comes back dropped.
    classes = []
    while not classes or classes[-1][0] != ERR_BUSOFF | ERR_CNT:
        m = recv_frames(victim, 1, errors=True)[0]
        classes.append((m.arbitration_id, m.data[1], m.data[6]))
    prot = [tec for cls, _, tec in classes if cls == ERR_PROT | ERR_BUSERROR | ERR_CNT]
    assert prot == [min(8 * k, 255) for k in range(1, 33)]   # TEC + 8 per error (the byte stops at 255)
    crtl = [(cls, data1, tec) for cls, data1, tec in classes if cls != ERR_PROT | ERR_BUSERROR | ERR_CNT]
    assert crtl == [(ERR_CRTL | ERR_CNT, CRTL_TX_WARNING, 96), (ERR_CRTL | ERR_CNT, CRTL_TX_PASSIVE, 128),
                    (ERR_BUSOFF | ERR_CNT, 0, 255)]
    assert victim.error_state.value == "bus_off" and victim.inflight == 0 and victim.tx_dropped == 1
    busctl.restart(ch, "victim")
    wait_nodes(ch, lambda ns: ns["victim"]["state"] == "active")
    back = [m.arbitration_id for m in recv_frames(victim, 2, errors=True)]
    assert back == [ERR_RESTARTED | ERR_CNT, ERR_CRTL | ERR_CNT] and victim.error_state.value == "active"
    victim.send(msg(0x321, b"\x02"))
    got = recv_frames(rx, 1)[0]
    assert (got.arbitration_id, bytes(got.data)) == (0x321, b"\x02")


def test_a_refused_request_changes_nothing(start_broker, buses):
    ch = start_broker(500_000)
    tx, rx = buses(ch, "tx"), buses(ch, "rx")
    for kind, args, message in (("corrupt", {"ids": ["NO_SUCH_MESSAGE"]}, "unknown message 'NO_SUCH_MESSAGE'"),
                                ("corrupt", {"ids": [0x123], "sender": "nobody"}, "unknown node 'nobody'"),
                                ("corrupt", {"ids": [0x123], "rate": 1.5}, "rate must be"),
                                ("babble", {"id": 0x800, "duration_ms": 10}, "not an 11-bit ID"),
                                ("stuck_dominant", {}, "duration_ms is needed"),
                                ("flood", {}, "unknown fault kind 'flood'")):
        with pytest.raises(busctl.BusCtlError, match=message):
            busctl.fault(ch, kind, **args)
    tx.send(msg(0x123, b"\x07"))
    got = recv_frames(rx, 1, errors=True)[0]
    assert not got.is_error_frame and got.arbitration_id == 0x123
    assert busctl.node(ch, "tx")["tx_errors"] == 0 and rx.recv(0.2) is None
    assert [row["name"] for row in busctl.nodes(ch)] == ["tx", "rx"]   # no babbler was added


def test_a_client_asking_another_bit_rate_is_refused_and_told_the_bus_s(start_broker):
    ch = start_broker(SLOW_BPS)
    with pytest.raises(can.CanInitializationError, match=f"runs at {SLOW_BPS} bit/s, not 500000"):
        localbus.LocalBus(ch, bus_bitrate=500_000)
    with pytest.raises(BusError, match=f"join it with --bitrate {SLOW_BPS}"):
        open_bus(BusConfig(backend="local", channel=ch, bitrate_bps=0, autostart_hub=False))
    with open_bus(BusConfig(backend="local", channel=ch, autostart_hub=False)) as handle:   # no rate asked
        assert handle.bus.bitrate == SLOW_BPS


@pytest.mark.parametrize("command", [["bus", "up", "--bus", "local"], ["up"], ["plant", "run"], ["plant", "serve"],
                                     ["controller", "run"], ["run"], ["exchange", "--role", "plant"],
                                     ["bus", "dump"], ["record"]])
@pytest.mark.parametrize("bad", ["-1", "abc", "nan", "2000000"])
def test_a_bad_bitrate_is_refused_with_the_range(command, bad, capsys):
    from hil_cli.main import main

    with pytest.raises(SystemExit) as exc:
        main([*command, "--bitrate", bad])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "Traceback" not in err
    assert "--bitrate" in err and "[0, 1000000]" in err, err


def test_bus_load_measures_the_bits_the_broker_sent_and_bus_ctl_asks_it(start_broker, buses):
    ch = start_broker(500_000)
    tx = buses(ch, "tx")
    cmd = supervise.start("load", [sys.executable, "-m", "hil_cli", "bus", "load", "--measure", str(scaled(3)),
                                   "--json", "--bus", "local", "--channel", ch, "--no-autostart-hub"],
                          stdout=supervise.LINES, stderr=supervise.STDOUT)
    try:
        assert cmd.wait_line("hil bus load: measuring", scaled(30)) is not None, cmd.tail()
        sent = [(0x100, bytes(range(8))), (0x12F, bytes([0x55] * 8)), (0x7F0, b"\x00\x01"), (0x7E1, bytes(8))]
        for f in sent:
            tx.send(msg(*f))
        assert cmd.wait(scaled(30)) == 0, cmd.tail()
    finally:
        cmd.stop()
    measured = json.loads(next(line for line in cmd.lines if line.startswith('{"measured"')))["measured"]
    assert measured["source"] == "wire" and measured["frames"] == len(sent)
    assert measured["bits"] == sum(wire_bits(*f) for f in sent)
    assert measured["contract"]["bits"] == wire_bits(*sent[0]) + wire_bits(*sent[1])   # STEER_CMD, PLANT_STATUS
    assert measured["xcp_res_daq"]["bits"] == wire_bits(*sent[3]) and measured["other"]["bits"] == wire_bits(*sent[2])
    span_bits = measured["duration_s"] * 500_000
    assert measured["load_pct"] == pytest.approx(100 * measured["bits"] / span_bits)
    # hil bus ctl: the same requests from the command line; a refusal is exit 2 and changes nothing.
    ok = supervise.start("ctl", [sys.executable, "-m", "hil_cli", "bus", "ctl", "nodes", "--channel", ch])
    refused = supervise.start("ctl", [sys.executable, "-m", "hil_cli", "bus", "ctl", "fault", "kind=bus_off",
                                      "node=nobody", "--channel", ch])
    try:
        assert ok.wait(scaled(30)) == 0 and refused.wait(scaled(30)) == 2
    finally:
        ok.stop()
        refused.stop()
    assert [row["name"] for row in json.loads("\n".join(ok.lines))["nodes"]] == ["tx"]
    assert "unknown node 'nobody'" in "\n".join(refused.lines)
