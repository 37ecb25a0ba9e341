from hil.clock import FakeClock, RateKeeper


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
