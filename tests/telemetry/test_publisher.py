"""Back-pressure: publish() never waits for Zenoh or subscribers; drops are counted, reliable ones surfaced."""

import threading
import time

import msgspec

from hil.telemetry import payloads as p
from hil.telemetry.publisher import TelemetryPublisher, TelemetrySubscriber
from hil.telemetry.topics import EVENTS, HEALTH, PLANT_STATE
from tests.telemetry.test_payloads_topics import _plant


class BlockingSession:
    """A stand-in session whose puts block until ``release`` is set (a wedged network)."""

    def __init__(self):
        self.release = threading.Event()
        self.entered = threading.Event()
        self.puts = []

    def declare_publisher(self, key, **_kw):
        outer = self

        class Pub:
            def put(self, data):
                outer.entered.set()
                outer.release.wait()
                outer.puts.append((key, data))

            def undeclare(self):
                pass

        return Pub()


def _run_with_watchdog(fn, limit_s=20.0):
    """Run fn in a thread; fail (not hang) if it does not return: a liveness check, not a timing one."""
    done = threading.Event()
    err = []

    def body():
        try:
            fn()
        except BaseException as e:
            err.append(e)
        finally:
            done.set()

    threading.Thread(target=body, daemon=True).start()
    assert done.wait(limit_s), "publish() blocked"
    if err:
        raise err[0]


def test_state_drops_oldest_and_counts_when_the_network_is_wedged():
    s = BlockingSession()
    pub = TelemetryPublisher(s, "plant", state_capacity=8)
    pub.publish(PLANT_STATE, _plant(cycle=0))
    assert s.entered.wait(5)  # the drainer holds sample 0 inside a blocked put
    n = 100
    _run_with_watchdog(lambda: [pub.publish(PLANT_STATE, _plant(cycle=k)) for k in range(1, n + 1)])
    assert pub.stats.enqueued == n + 1
    assert pub.stats.state_dropped == n - 8  # the queue keeps the newest 8
    s.release.set()
    assert pub.flush(5)
    cycles = [p.decode(d, p.PlantState).cycle for _, d in s.puts]
    assert cycles == [0, *range(n - 7, n + 1)], "the oldest samples were dropped, the newest kept, in order"
    pub.close()


def test_reliable_messages_are_never_dropped_silently():
    s = BlockingSession()
    pub = TelemetryPublisher(s, "controller", reliable_capacity=5)
    pub.event(p.Severity.INFO, "first", "goes into the wedged put")
    assert s.entered.wait(5)
    _run_with_watchdog(lambda: [pub.event(p.Severity.WARNING, f"e{k}", "x") for k in range(10)])
    assert pub.stats.reliable_dropped == 5  # queue of 5 full; the rest refused and counted
    assert pub.stats.state_dropped == 0
    s.release.set()
    assert pub.flush(5)
    codes = [p.decode(d, p.Event).code for _, d in s.puts]
    assert codes == ["first", "e0", "e1", "e2", "e3", "e4"]
    pub.close()


def test_health_and_events_go_to_the_service_keys(zpair):
    a, b = zpair
    subs = [TelemetrySubscriber(b, HEALTH, service="*"), TelemetrySubscriber(b, EVENTS, service="*")]
    time.sleep(0.5)
    with TelemetryPublisher(a, "plant") as pub:
        pub.event(p.Severity.ERROR, "timeout", "controller frames missing")
        pub.publish(HEALTH, p.Health(timestamp_ns=1, service="plant", window_s=1.0, cycle=1, period_mean_us=1e4,
                                     period_jitter_us=5.0, period_max_us=1e4, late_cycles=0, overruns=0,
                                     latency_us=1.0, bus_load_pct=30.0, frames_rx_per_s=1.0, frames_tx_per_s=1.0,
                                     e2e_errors=0, timeouts=1))
        pub.flush()
    got = {}
    deadline = time.monotonic() + 5
    while len(got) < 2 and time.monotonic() < deadline:
        for s in subs:
            for r in s.drain():
                got[r.key] = r.payload
        time.sleep(0.02)
    assert got["hil/plant/events"].code == "timeout" and got["hil/plant/events"].severity is p.Severity.ERROR
    assert got["hil/plant/health"].timeouts == 1


def test_a_slow_subscriber_does_not_block_the_publisher(zpair):
    a, b = zpair
    release = threading.Event()
    in_callback = threading.Event()

    def slow(_sample):
        in_callback.set()
        release.wait(30)

    sub = b.declare_subscriber(PLANT_STATE.key, slow)
    time.sleep(0.5)
    pub = TelemetryPublisher(a, "plant", state_capacity=16)
    n = 3000
    try:
        pub.publish(PLANT_STATE, _plant(cycle=0))
        assert in_callback.wait(5), "subscriber never called"
        # the subscriber is now stuck inside its callback; 3000 more samples must still be accepted at once
        _run_with_watchdog(lambda: [pub.publish(PLANT_STATE, _plant(cycle=k)) for k in range(1, n)])
        assert pub.stats.enqueued == n
    finally:
        release.set()
        pub.flush(5)
        pub.close()
        sub.undeclare()
    st = pub.stats
    assert st.put + st.state_dropped + st.put_errors == n


def test_subscriber_counts_malformed_payloads_and_keeps_going(zpair):
    a, b = zpair
    sub = TelemetrySubscriber(b, PLANT_STATE)
    time.sleep(0.5)
    a.put(PLANT_STATE.key, b"\x00garbage")
    a.put(PLANT_STATE.key, p.encode(_plant(cycle=42)))
    a.put(PLANT_STATE.key, msgspec.msgpack.encode({"not": "a plant state"}))
    deadline = time.monotonic() + 5
    good = []
    while (len(good) < 1 or sub.decode_errors < 2) and time.monotonic() < deadline:
        good += sub.drain()
        time.sleep(0.02)
    assert [r.payload.cycle for r in good] == [42]
    assert sub.decode_errors == 2
    assert "PlantState" in sub.last_error and "hil/plant/state" in sub.last_error
