"""`hil inject`'s bus faults on a timed local bus: the specifications, their refusal before anything runs, and what
the broker's bus model then does on the wire, checked against ISO 11898-1's rules worked out here (a transmit error
costs the sender 8, a good frame takes 1 off; bus-off past 255) and frame lengths from tests/test_timed_bus.py's
independent encoder. Waits are handshakes: `hil inject` prints each request it sent, frames are awaited; a guard
timeout only ends a test that hangs.
"""

from __future__ import annotations

import json
import time

import can
import pytest

from hil import busctl, supervise
from hil.contract import load_codec
from hil.faults.core import (
    BitErrors,
    BusOff,
    FaultSpecError,
    Saturate,
    StuckDominant,
    Window,
    parse_fault,
)
from hil_cli.main import main
from rig.campaign.judge import blocking
from tests.conftest import scaled
from tests.test_timed_bus import recv_frames, wait_nodes, wire_bits

BPS = 500_000
BIT_NS = 1e9 / BPS
MS = 1_000_000
VEH_MOTION_1 = 0x120


@pytest.fixture(scope="module")
def codec():
    return load_codec()


@pytest.fixture
def inject(tmp_path):
    """`hil inject` as a child process (stopped by its PID afterwards)."""
    children: list[supervise.Child] = []

    def start(channel: str, *specs: str) -> supervise.Child:
        faults = [a for spec in specs for a in ("--fault", spec)]
        child = supervise.start("inject", supervise.module_argv("hil_cli", "inject", *faults, "--bus", "local",
                                                               "--channel", channel, "--no-autostart-hub"))
        children.append(child)
        assert child.wait_line("READY", scaled(60)) is not None, child.tail()
        return child

    yield start
    supervise.stop_all(children)


def sent(child: supervise.Child) -> dict:
    """The next request `hil inject` sent, with the broker's answer."""
    while True:
        line = child.next_line(scaled(30))
        assert line is not None, child.tail()
        if line.startswith('{"sent"'):
            entry = json.loads(line)["sent"]
            assert "answer" in entry, entry
            return entry


def msg(can_id: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


# ------------------------------------------------------------------------------------------ specifications
def test_wire_specs_become_the_brokers_requests(codec):
    cases = {
        "biterr:VEH_MOTION_1:33%@1s-1500ms": (BitErrors, Window(1_000 * MS, 1_500 * MS),
                                              {"kind": "corrupt", "ids": [VEH_MOTION_1], "rate": 0.33, "count": None,
                                               "duration_ms": 500.0}),
        "biterr:any:1%:5": (BitErrors, Window(), {"kind": "corrupt", "ids": None, "rate": 0.01, "count": 5,
                                                  "duration_ms": None}),
        "biterr:sensors@0s-10c": (BitErrors, Window(0, 100 * MS),
                                  {"kind": "corrupt", "rate": 1.0, "count": None, "duration_ms": 100.0,
                                   "ids": sorted(s.frame_id for s in codec.sent_by("PLANT"))}),
        "busoff:controller@100c": (BusOff, Window(1_000 * MS), {"kind": "bus_off", "node": "controller"}),
        "stuck:100ms@2s": (StuckDominant, Window(2_000 * MS, 2_100 * MS),
                           {"kind": "stuck_dominant", "duration_ms": 100.0}),
        "stuck@2s-2050ms": (StuckDominant, Window(2_000 * MS, 2_050 * MS),
                            {"kind": "stuck_dominant", "duration_ms": 50.0}),
        "saturate:0x050@100c-150c": (Saturate, Window(1_000 * MS, 1_500 * MS),
                                     {"kind": "babble", "id": 0x050, "dlc": 8, "duration_ms": 500.0}),
        "saturate:STEER_FB:2@1s-2s": (Saturate, Window(1_000 * MS, 2_000 * MS),
                                      {"kind": "babble", "id": codec.spec("STEER_FB").frame_id, "dlc": 2,
                                       "duration_ms": 1000.0}),
    }
    for text, (cls, window, request) in cases.items():
        fault = parse_fault(text, codec)
        assert type(fault) is cls and fault.window == window and fault.request() == request, text
    assert parse_fault("busoff:plant@1s", codec).nodes() == {"plant"}


@pytest.mark.parametrize(("spec", "says"), [
    ("biterr:NO_SUCH_MESSAGE@1s-2s", "neither a CAN ID nor a message of the DBC"),
    ("biterr:0x7F0@1s-2s", "0x7F0 is not a message of the DBC"),
    ("biterr:VEH_MOTION_1", "needs an end"),
    ("biterr:VEH_MOTION_1:150%@1s-2s", "not in (0, 100] %"),
    ("busoff:plant@1s-2s", "bus-off is an instant"),
    ("busoff:no/such@1s", "is not a node name"),
    ("stuck@1s", "how long?"),
    ("stuck:20ms@1s-2s", "give the duration once"),
    ("stuck:61s@1s", "at most 60 s"),
    ("saturate:0x800@1s-2s", "not in [0, 2047]"),
    ("saturate:NO_SUCH_MESSAGE@1s-2s", "neither a CAN ID nor a message of the DBC"),
    ("saturate:0x050@1s", "needs its window's end"),
    ("saturate:0x050:9@1s-2s", "DLC 9 not in [0, 8]"),
    ("wobble:0x050@1s-2s", "choose from drop"),
])
def test_bad_wire_specs_are_refused(codec, spec, says):
    with pytest.raises(FaultSpecError) as exc:
        parse_fault(spec, codec)
    assert says in str(exc.value), str(exc.value)


# ------------------------------------------------------------------------------- refused before anything runs
def test_inject_refuses_bus_faults_it_cannot_carry_out_and_changes_nothing(start_broker, buses, capsys):
    timed, instant = start_broker(), start_broker(bitrate_bps=0)
    a, b = buses(timed, "a", receive_own_messages=True), buses(timed, "b", receive_own_messages=True)
    wait_nodes(timed, lambda n: {"a", "b"} <= set(n))
    refusals = [
        (["--fault", "busoff:nobody@0s", "--bus", "local", "--channel", timed], "no node 'nobody' on the bus"),
        (["--fault", "busoff:nobody@0s", "--bus", "local", "--channel", timed], "its nodes: a, b"),
        (["--fault", "stuck:5ms@0s", "--bus", "local", "--channel", instant], "is instant (bit rate 0)"),
        (["--fault", "stuck:5ms@0s", "--bus", "virtual", "--channel", "wirefault-test"], "need a timed local bus"),
        (["--fault", "stuck:5ms@0s", "--lockstep", "--bus", "local", "--channel", timed], "--lockstep"),
        (["--fault", "saturate:NOPE@0s-1s", "--bus", "local", "--channel", timed], "neither a CAN ID nor"),
        (["--fault", "stuck:5ms@0s", "--bus", "local", "--channel", str(timed) + ".none"], "timed local bus"),
    ]
    for argv, says in refusals:
        assert main(["inject", *argv, "--no-autostart-hub"]) == 2, argv
        err = capsys.readouterr().err
        assert says in err, (argv, err)
    # Nothing was asked of the bus: a frame goes through at once, with no error frame anywhere.
    a.send(msg(VEH_MOTION_1))
    recv_frames(b, 1)
    assert busctl.stats(timed)["error_frames"] == 0
    assert {r["name"]: r["state"] for r in busctl.nodes(timed)} == {"a": "active", "b": "active"}


# ---------------------------------------------------------------------------------------- on the wire
def test_bit_errors_are_retransmitted_and_cost_the_sender_8_each(start_broker, buses, inject):
    bus = start_broker()
    a, b = buses(bus, "a", receive_own_messages=True), buses(bus, "b", receive_own_messages=True)
    wait_nodes(bus, lambda n: {"a", "b"} <= set(n))
    child = inject(bus, "biterr:VEH_MOTION_1:100%:3@0s")
    a.send(msg(0x100))                       # the first frame starts the fault's clock; not a target
    entry = sent(child)
    assert entry["request"] == {"kind": "corrupt", "ids": [VEH_MOTION_1], "rate": 1.0, "count": 3,
                                "duration_ms": None}
    a.send(msg(VEH_MOTION_1, b"\x11" * 8))
    got = recv_frames(b, 2)
    assert [m.arbitration_id for m in got] == [0x100, VEH_MOTION_1]   # received once, after 3 failed attempts
    errors = [m for m in recv_frames(a, 5, errors=True) if m.is_error_frame]
    assert len(errors) == 3
    # TEC: +8 per transmit error, -1 per good frame: 0 -1 (floored at 0), then 3 x 8 - 1.
    row = busctl.node(bus, "a")
    assert (row["tec"], row["tx_errors"], row["state"]) == (3 * 8 - 1, 3, "active")
    assert busctl.node(bus, "b")["rx_errors"] == 3
    assert child.proc.wait(scaled(30)) == 0    # every request sent: it ends by itself
    summary = json.loads(child.lines[-1])
    assert [e["fault"] for e in summary["wire"]] == ["biterr"]


def test_bus_off_stuck_dominant_and_a_babbler(start_broker, buses, inject):
    bus = start_broker(restart_ms=0)
    a, b = buses(bus, "a", receive_own_messages=True), buses(bus, "b", receive_own_messages=True)
    wait_nodes(bus, lambda n: {"a", "b"} <= set(n))
    child = inject(bus, "stuck:300ms@0s", "saturate:0x000@400ms-500ms", "busoff:a@600ms")
    a.send(msg(0x100))
    recv_frames(b, 1)
    # Stuck dominant: nothing gets through until it ends; then the 11 recessive bits of the error delimiter and
    # intermission, then the frame.
    stuck = sent(child)["answer"]
    t_sent = time.monotonic_ns()
    assert t_sent < stuck["until_ns"], "the test's frame came after the stuck bus (a stalled machine)"
    a.send(msg(0x101, b"\x22" * 8))
    (m,) = recv_frames(b, 1)
    assert m.wire_ns >= stuck["until_ns"] + round((11 + wire_bits(0x101, b"\x22" * 8) - 3) * BIT_NS)
    # The babbler at 0x000 (8 zero bytes, its default) wins every arbitration for its 100 ms: the frame queued
    # meanwhile waits for its end, and the babbler sent the frames its window holds, back to back.
    babble = sent(child)["answer"]
    t_sent = time.monotonic_ns()
    assert t_sent < babble["until_ns"]
    a.send(msg(0x102))
    frames = []
    while not frames or frames[-1].arbitration_id != 0x102:
        frames += recv_frames(b, 1)
    assert frames[-1].wire_ns >= babble["until_ns"]
    babbled = [f for f in frames if f.arbitration_id == 0x000]
    length_ns = wire_bits(0x000, bytes(8)) * BIT_NS
    span = babble["until_ns"] - babble["start_ns"]
    assert span // length_ns - 1 <= len(babbled) <= span // length_ns + 2
    # Bus-off: each of a's next transmissions fails (TEC + 8) until its TEC passes 255: 32 attempts of its frame.
    assert sent(child)["answer"]["node"] == "a"
    a.send(msg(0x103))
    row = wait_nodes(bus, lambda n: n["a"]["state"] == "bus_off")["a"]
    assert (row["tx_errors"], row["tec"], row["bus_offs"], row["flushed"]) == (32, 256, 1, 1)
    assert busctl.node(bus, "b")["rx_frames"] == 1 + 1 + len(babbled) + 1   # not 0x103
    assert child.proc.wait(scaled(30)) == 0


def test_the_brokers_frame_trace_gives_each_frames_wait_and_a_low_babbler_blocks_at_most_one_frame(
        start_broker, buses):
    bus = start_broker()
    a, b = buses(bus, "a", receive_own_messages=True), buses(bus, "b", receive_own_messages=True)
    wait_nodes(bus, lambda n: {"a", "b"} <= set(n))
    assert busctl.trace(bus, start=True)["recording"]        # every frame from now on
    babble = busctl.fault(bus, "babble", id=0x7F0, duration_ms=300)
    burst = [msg(0x120 + k, bytes([k] * 8)) for k in range(4)]
    bursts = 0
    while bursts < 10 and time.monotonic_ns() < babble["until_ns"] - 50 * MS:
        a.send_burst(burst)
        ids: list[int] = []
        while 0x123 not in ids:      # handshake: the burst's last frame arrived
            ids += [m.arbitration_id for m in recv_frames(b, 1)]
        bursts += 1
    assert bursts > 0, "the babble ended before the first burst (a stalled machine)"
    # Read once the babbler has left the model (as the campaign reads, after its run): its frames keep its name.
    wait_nodes(bus, lambda n: n.get(babble["node"], {}).get("retired"))
    trace = busctl.trace(bus, since_ns=babble["start_ns"], stop=True)
    rows = list(zip(trace["id"], trace["node"], trace["t_queued_ns"], trace["t_start_ns"], trace["t_end_ns"],
                    strict=True))
    ours = [r for r in rows if r[1] == "a" and r[3] < babble["until_ns"]]
    assert ours and all(q <= s < e for _, _, q, s, e in ours)
    for can_id, _, _, s, e in ours:   # delivered at the end of EOF: the frame's length less the 3-bit intermission
        assert e - s == pytest.approx((wire_bits(can_id, bytes([can_id - 0x120] * 8)) - 3) * BIT_NS, abs=1)
    assert {node for can_id, node, *_ in rows if can_id == 0x7F0} == {babble["node"]}
    res = blocking(trace, babble["node"], {0x120, 0x121, 0x122, 0x123}, BIT_NS, until_ns=babble["until_ns"])
    assert res["frames"] == len(ours)
    assert 0 < res["worst_block_ns"] <= wire_bits(0x7F0, bytes(8)) * BIT_NS + 1
