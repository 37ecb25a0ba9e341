import pytest

from hil.telemetry.health import bus_load_pct, period_stats


def test_period_stats_by_hand():
    ps = period_stats([10_000_000, 10_000_000, 16_000_000, 8_000_000])
    # mean 11 ms; deviations -1, -1, +5, -3 ms -> variance (1 + 1 + 25 + 9) / 4 = 9 ms^2 -> 3 ms
    assert ps.mean_us == pytest.approx(11_000.0)
    assert ps.jitter_us == pytest.approx(3_000.0)
    assert ps.max_us == pytest.approx(16_000.0) and ps.late == 1


def test_period_stats_of_an_empty_window_is_nominal():
    ps = period_stats([])
    assert (ps.mean_us, ps.jitter_us, ps.late) == (10_000.0, 0.0, 0)


def test_bus_load_of_the_contract():
    # 11 eight-byte frames every 10 ms for one second: 29.7 % worst case (hil bus load's figure)
    assert bus_load_pct(1100, 1.0) == pytest.approx(29.7)
