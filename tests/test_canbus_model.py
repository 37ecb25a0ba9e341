"""hil.core.canbus.TimedBus against timelines worked out here from bit counts and ISO 11898-1's rules.

Frame lengths are can-utils' CFL_EXACT figures (tests/test_canframe.py checks them); at 500 kbit/s one bit
is 2000 ns. A frame of L bits started at t0 is delivered at t0 + (L - 3) bits and the bus is idle at t0 + L.
"""

from __future__ import annotations

import math
import random
from fractions import Fraction

import pytest

from hil.core.canbus import BusEvent, NodeState, TimedBus
from hil.core.canframe import Frame

BIT_NS = 2000
F_0AA = Frame(0x0AA, dlc=2, data=b"\xaa\x55")          # 65 bits
F_123 = Frame(0x123, dlc=8, data=bytes(8))             # 125 bits
F_7E0 = Frame(0x7E0, dlc=8, data=bytes.fromhex("02010C0000000000"))  # 123 bits
F_100 = Frame(0x100, dlc=1, data=b"\x01")              # 58 bits
# The longest 11-bit frame on the wire, 8 data bytes, worst stuffing, intermission included:
# 8n + 47 + (34 + 8n - 1) // 4 = 64 + 47 + 24 = 135 bits.
MAX_SFF_BITS = 135


def bits(n: int) -> int:
    return n * BIT_NS


def of(events: list[BusEvent], kind: str, node: int | None = None) -> list[BusEvent]:
    return [e for e in events if e.kind == kind and (node is None or e.node == node)]


def run_all(bus: TimedBus, until_ns: int = 10**10) -> list[BusEvent]:
    events = bus.advance(until_ns)
    assert events == sorted(events, key=lambda e: e.t_ns)
    return events


@pytest.mark.parametrize("bitrate", [0, -1, 1_000_001, 500_000.0, None])
def test_bad_bitrate_is_refused_with_the_range(bitrate):
    with pytest.raises(ValueError, match=r"1\.\.1000000"):
        TimedBus(bitrate)


def test_bitrate_limits_are_accepted():
    TimedBus(1)
    TimedBus(1_000_000)


def test_three_nodes_at_one_instant_go_lowest_id_first():
    bus = TimedBus(500_000)
    a, b, c = (bus.add_node(n) for n in "abc")
    t0 = 1000
    assert bus.submit(a, F_7E0, t0) and bus.submit(b, F_123, t0) and bus.submit(c, F_0AA, t0)
    assert bus.next_event_ns() == t0
    events = run_all(bus)
    done = of(events, "tx_done")
    assert [(e.node, e.frame) for e in done] == [(c, F_0AA), (b, F_123), (a, F_7E0)]
    s_c, s_b, s_a = t0, t0 + bits(65), t0 + bits(65 + 125)
    assert [e.t_start_ns for e in done] == [s_c, s_b, s_a]
    assert [e.t_ns for e in done] == [s_c + bits(62), s_b + bits(122), s_a + bits(120)]
    assert all(e.t_queued_ns == t0 for e in done)
    rx = of(events, "rx")
    assert sorted((e.node, e.frame.can_id) for e in rx) == sorted(
        [(a, 0x0AA), (b, 0x0AA), (a, 0x123), (c, 0x123), (b, 0x7E0), (c, 0x7E0)])
    for e in rx:
        twin = next(d for d in done if d.frame == e.frame)
        assert (e.t_ns, e.sender, e.t_start_ns) == (twin.t_ns, twin.node, twin.t_start_ns)


def test_back_to_back_frames_do_not_drift_at_an_odd_bitrate():
    bitrate, n_frames, t0 = 300_000, 300, 7  # 3333.3 ns bits
    bus = TimedBus(bitrate, tx_queue_frames=n_frames)
    a, _ = bus.add_node("a"), bus.add_node("b")
    for _ in range(n_frames):
        assert bus.submit(a, F_123, t0)
    done = of(run_all(bus), "tx_done")
    assert len(done) == n_frames

    def at(bit_count: int) -> int:  # nearest ns to t0 + bits * 1e9 / bitrate
        return t0 + math.floor(Fraction(bit_count * 10**9, bitrate) + Fraction(1, 2))

    assert [e.t_start_ns for e in done] == [at(k * 125) for k in range(n_frames)]
    assert [e.t_ns for e in done] == [at(k * 125 + 122) for k in range(n_frames)]


def test_fifo_is_strict_per_node():
    bus = TimedBus(500_000)
    a, b, c = (bus.add_node(n) for n in "abc")
    slow, urgent = Frame(0x700), Frame(0x050)
    bus.submit(a, slow, 0)
    bus.submit(a, urgent, 0)
    bus.submit(b, Frame(0x100), 0)
    bus.submit(c, Frame(0x600), 0)
    order = [e.frame.can_id for e in of(run_all(bus), "tx_done")]
    assert order == [0x100, 0x600, 0x700, 0x050]  # a's 0x050 waits behind its own 0x700


def test_frame_in_flight_is_not_preempted_and_idle_start_is_immediate():
    bus = TimedBus(500_000)
    a, b = bus.add_node("a"), bus.add_node("b")
    bus.submit(a, F_7E0, 5000)
    assert bus.advance(5000) == []          # a's frame is on the wire from 5000
    bus.submit(b, Frame(0x001), 5001)       # higher priority, one ns too late
    done = of(run_all(bus), "tx_done")
    assert [e.frame.can_id for e in done] == [0x7E0, 0x001]
    assert done[0].t_start_ns == 5000
    assert done[1].t_start_ns == 5000 + bits(123)  # at the idle after a's intermission
    assert done[1].t_queued_ns == 5001


def test_queue_full_and_bus_off_submits_are_refused_and_counted():
    bus = TimedBus(500_000, tx_queue_frames=2)
    a, _ = bus.add_node("a"), bus.add_node("b")
    assert [bus.submit(a, Frame(0x10 + i), 0) for i in range(4)] == [True, True, True, False]  # buffer + 2
    assert bus.node(a).enobufs == 1 and bus.node(a).queued == 3
    bus.advance(bits(60))                    # the first frame (DLC 0: at most 55 bits) is out
    assert bus.node(a).queued == 2
    assert bus.submit(a, Frame(0x20), bits(60))
    assert not bus.submit(a, Frame(0x21), bits(60))
    assert bus.node(a).enobufs == 2


def walk_attempts(t: int, errors: int, passive_from: int | None, at_bit: int) -> tuple[list[int], int]:
    """Start times of `errors` failed attempts from t (each p + 24 bits, + 8 suspend once error-passive after
    the error numbered `passive_from`, 1-based) and the start time of the attempt after them."""
    starts = []
    for k in range(1, errors + 1):
        starts.append(t)
        t += bits(at_bit + 24)
        if passive_from is not None and k >= passive_from:
            t += bits(8)
    return starts, t


def test_error_states_walked_by_hand():
    bus = TimedBus(500_000, tx_queue_frames=20)
    a, b = bus.add_node("a"), bus.add_node("b")
    p = 40  # in the data field of an 8-byte frame
    # Phase 1: 12 errors, TEC 8 .. 96 (warning at 96), REC of b 1 .. 12; then a success: TEC 95 -> active.
    bus.corrupt(sender=a, count=12, at_bit=p)
    bus.submit(a, F_123, 0)
    events = run_all(bus, 10**8)
    starts, t_ok = walk_attempts(0, 12, None, p)
    assert [(e.t_ns, e.tec) for e in of(events, "error", a)] == [
        (s + bits(p + 1), 8 * k) for k, s in enumerate(starts, 1)]
    assert [(e.t_ns, e.rec, e.error) for e in of(events, "error", b)] == [
        (s + bits(p + 7), k, "stuff") for k, s in enumerate(starts, 1)]
    assert [(e.t_ns, e.error, e.tec) for e in of(events, "state", a)] == [
        (starts[11] + bits(p + 1), "warning", 96), (t_ok + bits(122), "active", 95)]
    (rx,) = of(events, "rx", b)
    assert (rx.t_ns, rx.t_start_ns, rx.t_queued_ns, rx.rec) == (t_ok + bits(122), t_ok, 0, 11)
    assert bus.node(a).state is NodeState.ERROR_ACTIVE

    # Phase 2: 5 errors from TEC 95: 103 (warning) 111 119 127 135 (passive); a success: 134, still passive.
    t1 = 10**8
    bus.corrupt(sender=a, count=5, at_bit=p, start_ns=t1)
    bus.submit(a, F_123, t1)
    events = run_all(bus, 2 * 10**8)
    starts, t_ok = walk_attempts(t1, 5, 5, p)
    assert [e.tec for e in of(events, "error", a)] == [103, 111, 119, 127, 135]
    assert [e.rec for e in of(events, "error", b)] == [12, 13, 14, 15, 16]
    assert [(e.t_ns, e.error, e.tec) for e in of(events, "state", a)] == [
        (starts[0] + bits(p + 1), "warning", 103), (starts[4] + bits(p + 1), "passive", 135)]
    (done,) = of(events, "tx_done", a)
    assert (done.t_start_ns, done.tec, done.state) == (t_ok, 134, NodeState.ERROR_PASSIVE)
    assert of(events, "rx", b)[0].rec == 15

    # Phase 3: from TEC 134, +8 each: 142 .. 254 after 15 errors, 262 > 255 at the 16th: bus-off.
    t2 = 2 * 10**8
    bus.corrupt(sender=a, count=16, at_bit=p, start_ns=t2)
    for _ in range(3):
        bus.submit(a, F_123, t2)
    events = run_all(bus, 3 * 10**8)
    starts, _ = walk_attempts(t2, 16, 1, p)
    assert [e.tec for e in of(events, "error", a)] == [134 + 8 * k for k in range(1, 17)]
    assert [e.t_ns for e in of(events, "error", a)] == [s + bits(p + 1) for s in starts]
    assert [(e.t_ns, e.error) for e in of(events, "state", a)] == [(starts[15] + bits(p + 1), "bus_off")]
    assert of(events, "rx") == [] and of(events, "error", b)[-1].rec == 31
    status = bus.node(a)
    assert (status.state, status.flushed, status.queued, status.bus_offs) == (NodeState.BUS_OFF, 3, 0, 1)
    assert not bus.submit(a, F_123, 3 * 10**8) and bus.node(a).dropped_bus_off == 1

    # Recovery: a manual restart on an idle bus, then 128 x 11 recessive bits.
    t3 = 3 * 10**8 + 12345
    bus.restart(a, t3)
    events = run_all(bus, 4 * 10**8)
    assert [(e.t_ns, e.error, e.state) for e in of(events, "state", a)] == [
        (t3, "restarted", NodeState.BUS_OFF), (t3 + bits(128 * 11), "active", NodeState.ERROR_ACTIVE)]
    assert (bus.node(a).tec, bus.node(a).rec, bus.node(a).restarts) == (0, 0, 1)
    assert bus.submit(a, F_123, 4 * 10**8)
    assert len(of(run_all(bus), "rx", b)) == 1


def test_recovery_counts_frame_tails_as_eleven_recessive_bits():
    # b keeps the bus busy back to back while bus-off a recovers: each frame's ACK delimiter, EOF and
    # intermission are 11 recessive bits, one of the 128 runs; the partial run before the first SOF counts too.
    bus = TimedBus(500_000, tx_queue_frames=400)
    a, b, c = bus.add_node("a"), bus.add_node("b"), bus.add_node("c")
    bus.corrupt(sender=a, count=32, at_bit=40)
    bus.submit(a, F_123, 0)
    events = run_all(bus, 10**7)
    (off,) = [e for e in of(events, "state", a) if e.error == "bus_off"]
    t_restart = 10**7
    bus.restart(a, t_restart)
    for _ in range(300):
        bus.submit(b, F_123, t_restart + bits(5))
    events = run_all(bus, 10**9)
    # the bus was idle from its last error frame until b's first SOF at t_restart + 5 bits: 5 bits, no run.
    first_sof = t_restart + bits(5)
    assert off.t_ns < t_restart
    back = [e for e in of(events, "state", a) if e.error == "active"]
    # run k (1-based) ends at the k-th frame's end of intermission: first_sof + k * 125 bits
    assert back[0].t_ns == first_sof + bits(128 * 125)
    assert of(events, "rx", a)[0].t_start_ns == first_sof + bits(128 * 125)  # receives from the next frame on
    assert len(of(events, "rx", c)) == 300


def test_corrupted_frame_is_retransmitted_and_received_once():
    bus = TimedBus(500_000)
    a, b, c = (bus.add_node(n) for n in "abc")
    bus.corrupt(ids=frozenset({0x123}), count=1, at_bit=60)
    bus.submit(a, F_123, 0)
    bus.submit(b, F_100, bits(10))     # waits: the error frame is on the wire
    events = run_all(bus)
    assert [(e.node, e.error) for e in of(events, "error")] == [(a, "bit"), (b, "stuff"), (c, "stuff")]
    # the error frame ends at 60 + 24 bits; then b's 0x100 beats the retransmission of 0x123
    rx_c = of(events, "rx", c)
    assert [e.frame for e in rx_c] == [F_100, F_123]
    assert rx_c[0].t_start_ns == bits(84)
    assert rx_c[1].t_start_ns == bits(84 + 58) and rx_c[1].t_queued_ns == 0
    assert [e.frame for e in of(events, "rx", b)] == [F_123]
    assert len(of(events, "tx_done", a)) == 1
    stats = bus.stats()
    assert stats.error_frames == 1 and stats.frames_by_id == {0x100: 1, 0x123: 1}


def test_seeded_error_positions_fall_in_data_or_crc_and_repeat_per_seed():
    def error_offsets(seed: int) -> list[int]:
        bus = TimedBus(500_000, seed=seed, tx_queue_frames=50)
        a, _ = bus.add_node("a"), bus.add_node("b")
        bus.corrupt(sender=a, rate=0.5, count=20)
        for _ in range(40):
            bus.submit(a, F_123, 0)
        events = run_all(bus)
        starts = {e.t_ns: e.t_start_ns for e in of(events, "error", a)}
        return [(t - s) // BIT_NS - 1 for t, s in starts.items()]

    first = error_offsets(1)
    assert len(first) == 20
    # F_123 (see tests/test_canframe.py): no run of five before the data (000 1 00 1 000 11 000 1 000), so
    # the data starts at wire bit 19; the 14 stuff bits all fall before the CRC's last bit, unstuffed bit 97,
    # which is wire bit 97 + 14 = 111.
    assert all(19 <= p <= 111 for p in first)
    assert error_offsets(1) == first
    assert error_offsets(2) != first


def test_babbler_at_high_priority_starves_a_lower_one():
    bus = TimedBus(500_000)
    a, b = bus.add_node("a"), bus.add_node("b")
    until = 10_000_000
    babbler = bus.babble(0x050, start_ns=0, until_ns=until)
    assert bus.node(babbler).babbler
    bus.submit(a, F_100, 1_000_000)
    events = run_all(bus)
    (rx,) = [e for e in of(events, "rx", b) if e.frame == F_100]
    assert rx.t_start_ns >= until
    babble_rx = [e for e in of(events, "rx", b) if e.sender == babbler]
    last = max(e.t_start_ns for e in babble_rx)
    assert last < until <= rx.t_start_ns
    babble_bits = (babble_rx[1].t_start_ns - babble_rx[0].t_start_ns) // BIT_NS
    assert rx.t_start_ns == last + bits(babble_bits)   # straight after the babbler's last frame
    assert len(babble_rx) == math.ceil(until / bits(babble_bits))


def test_babbler_at_low_priority_delays_by_at_most_one_frame():
    bus = TimedBus(500_000)
    a, b = bus.add_node("a"), bus.add_node("b")
    bus.babble(0x7F0, start_ns=0, until_ns=10**9)
    rng = random.Random(11)
    t = 0
    worst = 0
    for _ in range(60):
        t += rng.randrange(1, 300_000)
        bus.advance(t)                           # as the broker does: run the bus up to now, then submit
        bus.submit(a, F_100, t)
        t += 1_000_000
        (rx,) = [e for e in of(bus.advance(t), "rx", b) if e.frame == F_100]
        worst = max(worst, rx.t_ns - rx.t_queued_ns)
        assert rx.t_ns - rx.t_queued_ns >= bits(58 - 3)
    assert worst <= bits(MAX_SFF_BITS + 58 - 3)


def test_stuck_dominant_drives_the_transmitter_bus_off_and_receivers_passive():
    bus = TimedBus(500_000, restart_ns=1_000_000)
    a, b, c = (bus.add_node(n) for n in "abc")
    onset, duration = 100_000, 10_000_000
    end = onset + duration
    bus.submit(a, F_123, 0)                       # on the wire at the onset (bit 50 of 125)
    bus.stuck_dominant(onset, duration)
    bus.submit(c, F_100, onset + 1000)            # during the fault: c is a receiver, its frame waits
    events = run_all(bus, end - 1)
    assert of(events, "rx") == [] and of(events, "tx_done") == []
    # a: bit error at the onset (TEC 8), +8 at 14, 22, ... bits: TEC 8 + 8k at onset + 14 + 8(k - 1).
    state_a = [(e.t_ns, e.error, e.tec) for e in of(events, "state", a)]
    assert state_a[:3] == [(onset + bits(94), "warning", 96), (onset + bits(126), "passive", 128),
                           (onset + bits(254), "bus_off", 256)]
    assert state_a[3][:2] == (onset + bits(254) + 1_000_000, "restarted")
    for r in (b, c):
        # stuff error 6 bits in (REC 1), then +8 at 20, 28, ...: REC 1 + 8m at onset + 20 + 8(m - 1)
        (err,) = of(events, "error", r)
        assert (err.t_ns, err.rec, err.error) == (onset + bits(6), 1, "stuff")
        assert [(e.t_ns, e.error, e.rec) for e in of(events, "state", r)] == [
            (onset + bits(108), "warning", 97), (onset + bits(140), "passive", 129)]
        assert bus.node(r).rec == 255           # 1 + 8 * 31 = 249, then the cap
    assert bus.node(a).flushed == 1
    events = run_all(bus)
    # after the fault: delimiter and intermission (11 bits), then c's frame; b's REC 255 > 127 -> 119
    (rx,) = of(events, "rx", b)
    assert (rx.frame, rx.t_start_ns, rx.rec) == (F_100, end + bits(11), 119)
    # a recovers from the end of the fault: 128 runs of 11 bits; c's frame and its tail interleave:
    # 11 bits of delimiter + intermission before c's SOF give one run, c's tail (11) another, then idle.
    (active,) = [e for e in of(events, "state", a) if e.error == "active"]
    t_idle = end + bits(11 + 58)
    assert active.t_ns == t_idle + bits(126 * 11)


def test_stuck_dominant_counters_bit_by_bit_at_the_start():
    bus = TimedBus(500_000)
    a, b = bus.add_node("a"), bus.add_node("b")
    onset = bits(1000)
    bus.stuck_dominant(onset, bits(100))
    bus.advance(onset - 1)
    bus.submit(a, F_123, onset - 1)          # on the wire for 1 ns when the fault begins
    seen = []
    for bit in (0, 5, 6, 13, 14, 19, 20, 21, 22, 28):
        bus.advance(onset + bits(bit))
        seen.append((bit, bus.node(a).tec, bus.node(b).rec))
    # a: 8 at the onset, +8 after the 14th dominant bit and each 8 more; b: 1 at bit 6, +8 at 6 + 14 = 20, 28
    assert seen == [(0, 8, 0), (5, 8, 0), (6, 8, 1), (13, 8, 1), (14, 16, 1), (19, 16, 1), (20, 16, 9),
                    (21, 16, 9), (22, 24, 9), (28, 24, 17)]


def test_error_passive_transmitter_suspends_and_lets_another_node_in():
    bus = TimedBus(500_000)
    a, b = bus.add_node("a"), bus.add_node("b")
    p = 30
    bus.corrupt(sender=a, count=17, at_bit=p)
    bus.submit(a, Frame(0x010, dlc=8, data=bytes(8)), 0)
    bus.submit(b, F_100, 0)
    done = of(run_all(bus), "tx_done")
    # a wins 16 times while active (0x010 < 0x100); the 16th error makes it passive (TEC 128), so it waits
    # 8 bits after that error frame and b, not suspended, takes the idle bus at once. Then a's 17th attempt
    # fails (TEC 136, still passive), it suspends again, and its 18th gets through.
    assert done[0].node == b and done[0].t_start_ns == bits(16 * (p + 24))
    assert done[1].node == a and done[1].t_start_ns == bits(16 * (p + 24) + 58 + (p + 24) + 8)


def test_stats_count_bits_like_canbusload_and_window_load():
    bus = TimedBus(500_000, tx_queue_frames=20)
    a, _ = bus.add_node("a"), bus.add_node("b")
    bus.advance(0)
    before = bus.stats()
    for _ in range(10):
        bus.submit(a, F_123, 0)
    bus.advance(10_000_000)
    after = bus.stats()
    assert after.bits_sent - before.bits_sent == 10 * 125
    assert after.bits_by_id == {0x123: 1250} and after.frames_by_id == {0x123: 10}
    assert after.load_pct(before) == pytest.approx(100 * 1250 / 5000)    # 5000 bit times in 10 ms
    assert after.busy_pct(before) == pytest.approx(100 * bits(1250) / 10_000_000)
    assert after.nodes[a].tx_frames == 10
    with pytest.raises(ValueError):
        before.load_pct(after)


def test_remove_node_and_unknown_nodes():
    bus = TimedBus(500_000)
    a, b = bus.add_node("a"), bus.add_node("b")
    bus.submit(a, F_123, 0)
    bus.advance(bits(10))
    bus.remove_node(a)                           # its frame on the wire completes, without a tx_done
    events = run_all(bus)
    assert [e.kind for e in events] == ["rx"] and events[0].node == b
    with pytest.raises(ValueError):
        bus.submit(a, F_123, 0)
    with pytest.raises(ValueError):
        bus.restart(b, 0)                        # not bus-off
