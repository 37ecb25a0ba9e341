import json
import subprocess
import sys

import pytest

from hil.contract import load_codec
from hil.core.busload import frame_bits_nominal, frame_bits_worst, measured_load_pct, message_set_load


def test_frame_lengths_follow_canframelen():
    # can-utils canframelen.h, 11-bit ID: 8 data bytes are 111 bits unstuffed and 135 bits worst case.
    assert frame_bits_nominal(8) == 111
    assert frame_bits_worst(8) == 135
    assert frame_bits_worst(0) == 55


def test_contract_load_is_within_budget():
    rows = message_set_load(load_codec().specs.values(), 500_000)
    assert len(rows) == 11  # the XCP frames are event frames, not cyclic
    for row in rows:
        # 135 bits every 10 ms at 500 kbit/s = 2.7 %
        assert row.load_worst_pct == pytest.approx(135 / 5000 * 100)
    total = sum(r.load_worst_pct for r in rows)
    assert total == pytest.approx(29.7)
    assert total <= 35.0


def test_measured_load():
    # 1100 eight-byte frames in one second = 11 frames per 10 ms.
    assert measured_load_pct([8] * 1100, 1.0) == pytest.approx(29.7)
    with pytest.raises(ValueError):
        measured_load_pct([8], 0)


def test_hil_bus_load_cli_prints_per_message_and_total():
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "bus", "load", "--json"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert {m["name"] for m in report["messages"]} >= {"STEER_CMD", "PLANT_STATUS"}
    assert report["total_worst_pct"] == pytest.approx(29.7)
    table = subprocess.run([sys.executable, "-m", "hil_cli", "bus", "load"], capture_output=True, text=True,
                           timeout=60, env={"COLUMNS": "120", "PATH": ""})
    assert table.returncode == 0
    assert "TOTAL" in table.stdout and "29.70" in table.stdout and "within the 35 % budget" in table.stdout


def test_hil_bus_load_over_budget_exits_3():
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "bus", "load", "--budget", "20", "--json"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3
