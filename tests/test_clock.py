import json
import os
import subprocess
import sys
import textwrap

import pytest

from hil.clock import FakeClock, RateKeeper
from tests.conftest import ROOT, scaled


def test_rate_keeper_hits_absolute_deadlines_on_a_fake_clock():
    clock = FakeClock(0)
    rate = RateKeeper(10_000_000, clock)
    stamps = []
    for _ in range(5):
        rate.keep_time()
        stamps.append(clock.now_ns())
    assert stamps == [10_000_000 * i for i in range(1, 6)]
    assert rate.stats.late == 0


def test_rate_keeper_counts_lateness_and_skips_after_a_stall():
    clock = FakeClock(0)
    rate = RateKeeper(10_000_000, clock, max_catch_up=3)
    rate.keep_time()                  # t = 10 ms
    clock.advance_ns(3_000_000)       # work takes 3 ms: on time for 20 ms
    assert rate.keep_time() == 0
    clock.advance_ns(100_000_000)     # a 100 ms VM stall
    lateness = rate.keep_time()
    assert lateness == 100_000_000 - 10_000_000 + 0
    assert rate.stats.late == 1 and rate.stats.skipped == 9
    # The next deadline is back on the 10 ms grid, not a burst of catch-up cycles.
    assert rate.next_deadline_ns % 10_000_000 == 0 and rate.next_deadline_ns > clock.now_ns()


def test_a_memory_locked_process_gives_new_threads_small_stacks_that_still_hold_deep_work():
    """mlockall(MCL_FUTURE) faults a new thread's whole stack in when it is created (5.6 ms for 8 MiB): the real-time
    setup makes new stacks small, and they must still carry deep recursion (Python and the json C encoder)."""
    code = textwrap.dedent("""
        import json, sys, threading
        from hil.timing import LOCKED_THREAD_STACK_BYTES, realtime_setup
        res = realtime_setup(fifo_priority=None, freeze_gc=False)
        if not res.memory_locked:
            print("NOT LOCKED", res.notices)
            sys.exit(0)
        out = {"stack": threading.stack_size() == LOCKED_THREAD_STACK_BYTES, "limit": sys.getrecursionlimit()}
        def work():
            def down(n):
                return 0 if n == 0 else 1 + down(n - 1)
            nested = []
            for _ in range(900):
                nested = [nested]
            out["depth"] = down(out["limit"] - 50)
            out["json"] = len(json.dumps(nested))
        t = threading.Thread(target=work)
        t.start()
        t.join()
        print(json.dumps(out))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=scaled(60), cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    if proc.stdout.startswith("NOT LOCKED"):
        if os.environ.get("CI"):
            pytest.fail(proc.stdout)
        pytest.skip(proc.stdout)
    out = json.loads(proc.stdout)
    assert out["stack"] and out["depth"] == out["limit"] - 50 and out["json"] == 2 * 900 + 2, out


def test_the_real_time_setup_hands_the_gil_over_within_half_a_millisecond():
    """A service's other threads (telemetry, calibration) must not keep its loop's thread waiting for the GIL
    for Python's default 5 ms: a bench found answers late by 6-8 ms behind them."""
    code = textwrap.dedent("""
        import json, sys
        from hil.timing import GIL_SWITCH_INTERVAL_S, realtime_setup
        before = sys.getswitchinterval()
        res = realtime_setup(fifo_priority=None, lock_memory=False, freeze_gc=False)
        print(json.dumps([before, sys.getswitchinterval(), res.switch_interval_s, GIL_SWITCH_INTERVAL_S]))
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=scaled(60), cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    before, after, reported, limit = json.loads(proc.stdout)
    assert before == 0.005 and limit <= 0.0005
    assert after == pytest.approx(reported) and after <= limit * 1.01


def test_the_idle_collector_collects_the_young_generation_where_there_is_slack_and_the_oldest_chosen_rarely(
        monkeypatch):
    import gc

    from hil import timing

    calls = []
    monkeypatch.setattr(gc, "collect", lambda generation=2: calls.append(generation))
    now = [0]
    monkeypatch.setattr(timing.time, "monotonic_ns", lambda: now[0])
    c = timing.IdleCollector(every_s=1.0, full_every=3, min_slack_ns=2_000_000, oldest=1)
    c.maybe(1_000_000)                 # not enough slack: nothing
    assert calls == []
    for _ in range(6):
        now[0] += 1_000_000_000
        c.maybe(5_000_000)
        c.maybe(5_000_000)             # at most once per every_s
    assert calls == [0, 0, 1, 0, 0, 1] and c.collections == 6
