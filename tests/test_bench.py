"""`hil bench`: the analysis (hil.latency) on synthetic stage timestamps against numbers worked out by hand, and
one short real bench whose report must be complete and self-consistent. No wall-clock assertions: timing
numbers belong in the bench's output, not here."""

from __future__ import annotations

import bisect
import csv
import json
import math
import os
import subprocess
import sys
import uuid

import numpy as np
import pytest

from controller_svc.core.types import FaultFlags
from hil import latency as L
from hil.core.canframe import Frame
from hil.timing import CONTROLLER_COLUMNS, PLANT_COLUMNS, load_timing
from hil_cli.main import main
from rig.bench.plan import plan_runs
from tests.conftest import ROOT
from tests.test_canframe import ref_length

MS = 1_000_000
US = 1_000


# --------------------------------------------------------------------------------------------- synthetic logs
def plant_log(deadlines, lateness, tx_after=500 * US, cmd_rx=None, cycles=None):
    deadlines = np.asarray(deadlines, dtype=np.int64)
    wake = deadlines + np.asarray(lateness, dtype=np.int64)
    n = len(deadlines)
    log = {"cycle": np.arange(n, dtype=np.int64) if cycles is None else np.asarray(cycles, dtype=np.int64),
           "deadline_ns": deadlines, "wake_ns": wake, "tx_ns": wake + tx_after,
           "cmd_rx_ns": np.full(n, -1, dtype=np.int64) if cmd_rx is None else np.asarray(cmd_rx, dtype=np.int64),
           "apply_step": np.full(n, -1, dtype=np.int64)}
    assert set(log) == set(PLANT_COLUMNS)
    return log


def ctrl_log(rows):
    """rows: (cycle, rx, start, end, tx, deadline, mode, flags)."""
    table = np.asarray(rows, dtype=np.int64).reshape(len(rows), len(CONTROLLER_COLUMNS))
    return {c: table[:, i] for i, c in enumerate(CONTROLLER_COLUMNS)}


def test_inputs_held_bit_is_the_controllers():
    assert FaultFlags.INPUTS_HELD == L.INPUTS_HELD
    assert L.DEGRADED == 2


def test_nearest_rank_percentiles_by_hand():
    v = np.arange(1, 11) * MS          # 1..10 ms
    s = L.stats_ms(v)
    # ceil(0.5*10) = 5th -> 5 ms; ceil(0.99*10) = 10th -> 10 ms; ceil(0.999*10) = 10th
    assert (s["n"], s["min"], s["p50"], s["p99"], s["p999"], s["max"]) == (10, 1.0, 5.0, 10.0, 10.0, 10.0)
    assert s["mean"] == 5.5
    big = np.arange(1, 1001) * US      # 1..1000 us: p99 = 990th = 0.99 ms, p99.9 = 999th
    s = L.stats_ms(big)
    assert (s["p50"], s["p99"], s["p999"], s["max"]) == (0.5, 0.99, 0.999, 1.0)
    assert L.stats_ms([])["p50"] is None


def test_plant_lateness_period_and_a_stall_by_hand():
    # 10 cycles on a 10 ms grid; lateness in us; cycle 4 wakes 12 ms late (a stall)
    late_us = [100, 200, 100, 100, 12_000, 2_500, 100, 100, 100, 300]
    p = plant_log(np.arange(10) * 10 * MS, np.asarray(late_us) * US)
    j = L.plant_jitter(p)
    assert j["cycles"] == 10 and j["periods"] == 9
    lat = j["lateness_ms"]
    # sorted: 0.1 x6, 0.2, 0.3, 2.5, 12.0 -> p50 = 5th = 0.1, p99 = 10th = 12.0; mean 15.6 / 10
    assert (lat["p50"], lat["p99"], lat["p999"], lat["max"], lat["min"]) == (0.1, 12.0, 12.0, 12.0, 0.1)
    assert lat["mean"] == pytest.approx(1.56)
    # periods 10 + diff(lateness): 10.1, 9.9, 10, 21.9, 0.5, 7.6, 10, 10, 10.2
    assert j["period_ms"]["max"] == pytest.approx(21.9)
    assert j["period_ms"]["min"] == pytest.approx(0.5)
    assert j["period_error_ms"]["max"] == pytest.approx(11.9)
    assert j["mean_period_ms"] == pytest.approx(90.2 / 9)
    periods = np.array([10.1, 9.9, 10, 21.9, 0.5, 7.6, 10, 10, 10.2])
    assert j["std_over_period"] == pytest.approx(periods.std() / 10, rel=1e-6)
    assert j["overruns"] == 1                  # only 21.9 ms is late by more than one period
    assert j["stall_samples"] == 1 and j["stall_events"] == 1
    assert j["skipped_deadlines"] == 0
    assert sum(j["lateness_histogram"]["counts"]) == 10


def test_skipped_deadlines_and_stall_events():
    deadlines = np.array([0, 10, 20, 60, 70, 80]) * MS           # the rate keeper dropped 30 and 40 and 50
    lateness = np.array([0, 0, 6, 7, 0, 8]) * MS                  # two runs of > 5 ms late: 2 events, 3 samples
    j = L.plant_jitter(plant_log(deadlines, lateness))
    assert j["skipped_deadlines"] == 3
    assert j["stall_samples"] == 3 and j["stall_events"] == 2
    assert L.stall_events(np.array([True, True, False, True])) == 2
    assert L.stall_events(np.array([], dtype=bool)) == 0


def test_window_selects_by_wake_up():
    p = plant_log(np.arange(10) * 10 * MS, np.zeros(10))
    assert L.plant_jitter(p, (20 * MS, 50 * MS))["cycles"] == 4   # 20, 30, 40, 50 inclusive


def _answered_cycle(p_tx, cycle, out=200, queue=10, compute=400, send=30, back=250):
    rx = p_tx + out * US
    start = rx + queue * US
    end = start + compute * US
    tx = end + send * US
    return (cycle, rx, start, end, tx, 0, 1, 0), tx + back * US


def test_end_to_end_breakdown_missing_late_and_held_answers_by_hand():
    n = 6
    p = plant_log(np.arange(n) * 10 * MS, np.zeros(n))
    tx = p["tx_ns"]
    rows, cmd = [], np.full(n, -1, dtype=np.int64)
    # cycle 0: the reference case 0.2 + 0.01 + 0.4 + 0.03 + 0.25 = 0.89 ms
    r, cmd[0] = _answered_cycle(tx[0], 0)
    rows.append(r)
    # cycle 1: a slow compute, 2.0 ms -> total 2.49 ms
    r, cmd[1] = _answered_cycle(tx[1], 1, compute=2000)
    rows.append(r)
    # cycle 2: missing (the controller never reacted), its timer ran cycle 2 on held inputs after the
    # plant's next deadline, so the plant took no answer either
    rows.append((2, -1, tx[2] + 15 * MS, tx[2] + 15 * MS + 300 * US, tx[2] + 15 * MS + 320 * US, 1, 1,
                 int(FaultFlags.INPUT_TIMEOUT | FaultFlags.INPUTS_HELD)))
    # cycle 3: late: the controller reacted, but after the plant's next deadline (no receipt recorded)
    rows.append(_answered_cycle(tx[3], 3, out=12_000)[0])
    # cycle 4: answered on held inputs: the timer's row for cycle 4 left before the sensor frames arrived and
    # is what the plant received; the reaction came after the plant's receipt
    held_tx = tx[4] + 100 * US
    rows.append((4, -1, held_tx - 300 * US, held_tx - 20 * US, held_tx, 1, 2, int(FaultFlags.INPUTS_HELD)))
    cmd[4] = held_tx + 200 * US
    rows.append(_answered_cycle(tx[4], 4, out=3000)[0])
    # cycle 5: answered with a negative stamp difference (the controller's TX stamp after the plant's receipt)
    r, cmd[5] = _answered_cycle(tx[5], 5, back=-20)
    rows.append(r)
    p["cmd_rx_ns"] = cmd
    c = ctrl_log(rows)
    status, match = L.join_cycles(p, c)
    assert list(status) == [L.ANSWERED, L.ANSWERED, L.MISSING, L.LATE, L.ANSWERED_ON_HELD, L.ANSWERED]
    assert match[0] == 0 and match[2] == -1 and match[3] == 3 and match[4] == 5
    summary, parts = L.end_to_end(p, c)
    assert (summary["answered"], summary["answered_on_held"], summary["late"], summary["missing"]) == (3, 1, 1, 1)
    assert summary["unanswered"] == 2 and summary["plant_cycles"] == 6
    assert list(parts["total"]) == [890 * US, 2490 * US, 620 * US]
    assert list(parts["compute"]) == [400 * US, 2000 * US, 400 * US]
    assert list(parts["transport_back"]) == [250 * US, 250 * US, -20 * US]
    assert summary["negative_part_cycles"] == 1
    assert summary["total_ms"]["p50"] == 0.89 and summary["total_ms"]["max"] == 2.49
    assert summary["max_abs_residual_ns"] == 0
    assert summary["p99_all_cycles_ms"] is None          # 3 of 6 cycles without a timely reaction
    assert summary["mean_total_ms"] == pytest.approx(summary["sum_of_part_means_ms"])
    ctrl = L.controller_jitter(c)
    assert (ctrl["rows"], ctrl["deadline_cycles"], ctrl["held_cycles"], ctrl["degraded_cycles"]) == (7, 2, 2, 1)
    assert ctrl["reaction_cycles"] == 5


def test_join_survives_the_plant_restarting_its_counter():
    # two runs back to back, cycles 0..2 twice; each answer belongs to the run it was sent in
    p = plant_log(np.arange(6) * 10 * MS, np.zeros(6), cycles=[0, 1, 2, 0, 1, 2])
    rows, cmd = [], []
    for i in range(6):
        r, rx = _answered_cycle(p["tx_ns"][i], int(p["cycle"][i]), compute=100 * (i + 1))
        rows.append(r)
        cmd.append(rx)
    p["cmd_rx_ns"] = np.asarray(cmd)
    status, match = L.join_cycles(p, ctrl_log(rows))
    assert list(match) == [0, 1, 2, 3, 4, 5] and (status == L.ANSWERED).all()
    summary, _ = L.end_to_end(p, ctrl_log(rows))
    # compute 0.1..0.6 ms on top of 0.49 ms: the p99 of six is the largest, 0.6 + 0.49
    assert summary["p99_all_cycles_ms"] == summary["total_ms"]["p99"] == pytest.approx(1.09)


def test_reference_stall_and_checks_by_hand():
    lat = np.array([10 * US] * 99 + [60 * MS])
    ref = L.reference_summary(lat, "cyclictest")
    assert ref["samples"] == 100 and ref["stalls"] == 1
    assert ref["lateness_ms"]["p99"] == 0.01 and ref["lateness_ms"]["p999"] == 60.0
    assert sum(ref["lateness_histogram"]["counts"]) == 100
    limit, note = L.lateness_limit_ns(0.01 * MS)
    assert limit == L.LATENESS_FLOOR_NS and "floor" in note
    limit, note = L.lateness_limit_ns(0.4 * MS)
    assert limit == pytest.approx(0.8 * MS) and note == ""
    plant = L.plant_jitter(plant_log(np.arange(100) * 10 * MS, np.full(100, 100 * US)))
    ctrl = {"degraded_cycles": 2}
    e2e = {"total_ms": {"p99": 2.5}, "unanswered": 1}
    checks = {c["name"]: c for c in L.run_checks(plant, ctrl, e2e, ref)}
    assert len(checks) == 6
    assert checks["late or unanswered plant cycles <= reference stalls"]["passed"]   # 1 <= 1
    e2e["unanswered"] = 2
    assert not {c["name"]: c for c in L.run_checks(plant, ctrl, e2e, ref)}[
        "late or unanswered plant cycles <= reference stalls"]["passed"]
    assert checks["mean plant period within 1 % of 10 ms"]["passed"]
    assert checks["plant period std/period"]["passed"]
    assert checks["end-to-end latency p99"]["passed"]
    assert not checks["degraded controller cycles <= reference stalls"]["passed"]   # 2 > 1
    # With the stall sampler's report the bound is the machine's stalls on every CPU, not the reference's one.
    sampler = {"thread": {"0": {"cycles": 999, "min": 2, "max": 7600, "avg": 9.0, "cpu": 0,
                                "histogram": {"3": 997, "5001": 1, "7600": 1}},
                          "1": {"cycles": 1000, "min": 2, "max": 30000, "avg": 40.0, "cpu": 1,
                                "histogram": {"3": 998, "4999": 1}}}}   # and one overflow (30 ms)
    machine = L.machine_stalls(sampler, 1000)
    assert machine["per_cpu"] == [2, 1] and machine["stalls"] == 3 and machine["cpus"] == [0, 1]
    e2e["unanswered"] = 3
    sampled = {c["name"]: c for c in L.run_checks(plant, {"degraded_cycles": 3}, e2e,
                                                  {**ref, "machine_stalls": machine})}
    assert sampled["late or unanswered plant cycles <= reference stalls"]["passed"]   # 3 <= 3
    assert sampled["degraded controller cycles <= reference stalls"]["passed"]
    e2e["unanswered"] = 4
    assert not {c["name"]: c for c in L.run_checks(plant, ctrl, e2e, {**ref, "machine_stalls": machine})}[
        "late or unanswered plant cycles <= reference stalls"]["passed"]
    lateness = checks["wake-up lateness p99 <= max(2x reference p99, 0.5 ms)"]
    assert lateness["passed"] and lateness["limit"] == 0.5 and lateness["note"]
    assert L.ratios({"p50": 1.0, "p99": 2.0, "p999": 3.0, "max": 4.0},
                    {"p50": 2.0, "p99": 0, "p999": None, "max": 1.0}) == {"p50": 0.5, "p99": None, "p999": None,
                                                                          "max": 4.0}


def test_cyclictest_output_parsing():
    text = ("Max CPUs = 2\n# /dev/cpu_dma_latency set to 0us\nThread 0 Interval: 10000\n"
            "       0:       0:      11\n       0:       1:      10\n       0:       2:   95768\n"
            "       1:       0:       7\n")
    assert list(L.parse_cyclictest_verbose(text)) == [11, 10, 95768]
    report = {"thread": {"0": {"histogram": {"10": 1, "11": 1}, "cycles": 3, "min": 10, "max": 95768, "avg": 1}}}
    h = L.cyclictest_histogram(report)
    assert (h["cycles"], h["histogram_total"], h["overflows"], h["over_stall_threshold"]) == (3, 2, 1, 1)


def test_bus_load_and_arbitration_by_hand():
    # 100 cycles of 7 + 4 frames in 1 s: 1100 x 135 bit / 500 kbit = 29.7 %
    b = L.bus_load({"plant": 700, "controller": 400}, 1.0)
    assert b["total_pct"] == pytest.approx(29.7)
    assert b["load_pct"]["plant"] == pytest.approx(18.9)
    ours = [0x100, 0x101, 0x108, 0x109, 0x120, 0x121, 0x122, 0x123, 0x124, 0x125, 0x12F]
    quiet = L.can_arbitration(ours, 7, 4)
    assert quiet["frame_time_us"] == 270.0 and quiet["blocking_us"] == 0
    assert quiet["wire_time_us"] == 11 * 270.0 and quiet["round_trip_added_us"] == 11 * 270.0
    flood = L.can_arbitration(ours, 7, 4, range(0x700, 0x7E0))
    assert flood["higher_priority_other_ids"] == 0 and flood["blocking_us"] == 270.0
    assert flood["added_by_other_traffic_us"] == 540.0
    assert flood["out_us"] == 270 + 7 * 270 and flood["back_us"] == 270 + 4 * 270
    assert L.can_arbitration(ours, 7, 4, [0x050])["higher_priority_other_ids"] == 1


# ----------------------------------------------------------------------------------------------- the runner
def test_plan_runs_side_by_side():
    def resolve(name):
        return "hub" if name == "auto" else name

    labels = [r.label for r in plan_runs(["auto"], ["cpu", "bus"], resolve)]
    assert labels == ["hub", "hub+cpu", "hub+bus", "hub+cpu+bus"]
    labels = [r.label for r in plan_runs(["local"], ["browser"], resolve)]
    assert labels == ["local", "local+browser"]
    labels = [r.label for r in plan_runs(["local", "hub", "auto"], [], resolve)]
    assert labels == ["local", "hub"]


@pytest.mark.parametrize("argv, message", [
    (["--duration", "-1"], "duration"),
    (["--duration", "abc"], "not a number"),
    (["--bus", "nope"], "unknown bus 'nope'"),
    (["--bus", "local,virtual"], "in-process only"),
    (["--load", "gpu"], "unknown load"),
    (["--bus-load-pct", "150"], "not in (0, 100]"),
    (["--bitrate", "-1"], "not in [0, 1000000]"),
    (["--bitrate", "2000000"], "not in [0, 1000000]"),
    (["--bitrate", "250k"], "bit/s"),
])
def test_bad_arguments_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "latency", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


# 11 frames of 8 bytes at worst-case stuffing, 55 + 10 * 8 = 135 bits each, every 10 ms
CONTRACT_WORST_BPS = 11 * 135 * 100


@pytest.mark.parametrize("argv, message", [
    (["--bus", "local", "--bitrate", str(CONTRACT_WORST_BPS - 1)], f"at least {CONTRACT_WORST_BPS} bit/s"),
    (["--bus", "local", "--bitrate", "0", "--load", "babble"], "--load babble"),
    (["--bus", "hub", "--load", "babble"], "--load babble"),
    (["--bus", "hub", "--load", "daq"], "--load daq"),
])
def test_a_bus_too_slow_for_the_contract_or_babble_without_a_wire_is_refused(argv, message, capsys, tmp_path):
    assert main(["bench", "latency", "--out", str(tmp_path / "out"), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()   # refused before anything ran


def test_the_flood_counts_only_the_frames_the_bus_took(tmp_path):
    """A flood far beyond what a one-frame transmit queue holds: the frames refused (ENOBUFS) are counted apart,
    and what it reports as sent is what the bus carried (the broker's own count), give or take the one frame in
    flight when it left."""
    from hil import busctl, localbus
    from hil.bus import LocalBrokerProcess

    path = str(tmp_path / "bus.sock")
    broker = LocalBrokerProcess(path, bitrate_bps=500_000, tx_queue_frames=0)
    flood = listener = None
    try:
        listener = localbus.LocalBus(path, node_name="listener")
        flood = subprocess.Popen([sys.executable, "-m", "rig.bench.workers", "flood", "--bus", "local", "--channel",
                                  path, "--bitrate", "500000", "--pct", "95"], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
        assert flood.stdout.readline().strip() == "READY"
        for _ in range(1000):   # the flood runs: a thousand of its frames arrived
            assert listener.recv(30) is not None
        flood.terminate()
        out, err = flood.communicate(timeout=30)
        assert flood.returncode == 0, err
        result = json.loads(out.strip().splitlines()[-1])
        carried = busctl.stats(path)["frames_sent"]
    finally:
        if flood is not None and flood.poll() is None:
            flood.kill()
            flood.wait(10)
        if listener is not None:
            listener.shutdown()
        broker.close()
    assert result["refused_enobufs"] > 0
    assert result["frames"] - 1 <= carried <= result["frames"]


def test_python_reference_loop_writes_its_window(tmp_path):
    out = tmp_path / "ref.json"
    proc = subprocess.run([sys.executable, "-m", "rig.bench.workers", "pyref", "--n", "20", "--out",
                           str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert len(data["lateness_ns"]) == 20 and data["end_ns"] > data["start_ns"]


def _stats_dicts(obj, path=""):
    if isinstance(obj, dict):
        if {"p50", "p99", "p999", "max", "n"} <= obj.keys():
            yield path, obj
        for k, v in obj.items():
            yield from _stats_dicts(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _stats_dicts(v, f"{path}[{i}]")


@pytest.mark.slow
def test_a_short_timed_bench_with_babble_is_complete_self_consistent_and_on_the_model(tmp_path):
    """One bench on the timed local bus (500 kbit/s, the default), unloaded and with the babbler: the report is
    complete and consistent, every cycle's wire time is the model's (frame lengths from the frames' contents,
    encoded here independently) and under the babble every contract frame's extra delay is within its bound."""
    out = tmp_path / "bench"
    channel = f"bt-{uuid.uuid4().hex[:8]}"
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "bench", "latency", "--duration", "3", "--warmup", "1",
                           "--bus", "local", "--load", "babble", "--channel", channel, "--pings", "20",
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env=os.environ.copy())
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "End-to-end" in proc.stdout and "Traceback" not in proc.stderr
    report = json.loads((out / "bench.json").read_text())
    assert (out / "summary.txt").read_text() == proc.stdout
    assert report["settings"]["duration_s"] == 3 and report["settings"]["warmup_s"] == 1
    assert report["settings"]["bitrate_bps"] == 500_000
    assert set(report["thresholds"]) >= {"e2e_p99_max_ms", "lateness_floor_ms", "std_over_period_max"}
    run, babbled = report["runs"]
    assert (run["label"], babbled["label"]) == ("local", "local+babble")
    for name in report["plots"]:
        assert (out / name).stat().st_size > 1000
    assert {"lateness_local.png", "latency_local.png"} <= set(report["plots"])
    assert all(babbled["consistency"].values()), babbled["consistency"]
    _check_wire_time_is_the_model(out / "local", run)
    _check_babble_within_the_bound(out / "local+babble", babbled)

    plant, ctrl, e2e, ref = run["plant"], run["controller"], run["end_to_end"], run["reference"]
    # counts match the cycles
    assert plant["cycles"] > 0
    assert plant["periods"] == plant["cycles"] - 1
    assert plant["lateness_ms"]["n"] == plant["cycles"] == sum(plant["lateness_histogram"]["counts"])
    assert e2e["plant_cycles"] == plant["cycles"]
    assert e2e["answered"] + e2e["answered_on_held"] + e2e["late"] + e2e["missing"] == plant["cycles"]
    assert e2e["unanswered"] == e2e["late"] + e2e["missing"]
    assert e2e["total_ms"]["n"] == e2e["answered"] > 0
    assert all(part["n"] == e2e["answered"] for part in e2e["parts_ms"].values())
    assert ctrl["rows"] == ctrl["reaction_cycles"] + ctrl["deadline_cycles"]
    assert ctrl["degraded_cycles"] <= ctrl["rows"] and ctrl["held_cycles"] <= ctrl["rows"]
    assert run["bus_load"]["frames"] == {"plant": 7 * plant["cycles"], "controller": 4 * ctrl["rows"]}
    # percentiles ordered everywhere
    found = list(_stats_dicts(report))
    assert len(found) > 10
    for path, s in found:
        if s["n"]:
            assert s["min"] <= s["p50"] <= s["p99"] <= s["p999"] <= s["max"], path
    # the breakdown sums to the total within 5 %, per cycle (from the raw timing files) and in the mean
    assert abs(e2e["sum_of_part_means_ms"] - e2e["mean_total_ms"]) <= L.BREAKDOWN_TOLERANCE * e2e["mean_total_ms"]
    d = out / "local"
    _, parts = L.end_to_end(load_timing(d, "plant"), load_timing(d, "controller"),
                            (run["window"]["start_ns"], run["window"]["end_ns"]))
    total = parts["total"].astype(float)
    summed = sum(parts[p] for p in L.PARTS).astype(float)
    assert len(total) == e2e["answered"]
    assert np.all(np.abs(summed - total) <= L.BREAKDOWN_TOLERANCE * np.abs(total))
    # the reference section
    assert ref["kind"] in ("cyclictest", "python")
    assert ref["samples"] == ref["expected_samples"] == 300 == sum(ref["lateness_histogram"]["counts"])
    assert isinstance(ref["stalls"], int) and ref["stall_threshold_ms"] == 5.0
    if ref["kind"] == "cyclictest":
        assert ref["histogram_report"]["cycles"] == ref["samples"]
        assert ref["histogram_report"]["over_stall_threshold"] == ref["stalls"]
        # the stall sampler: a pinned 1 ms thread on every CPU, its stalls summed
        machine = ref["machine_stalls"]
        assert sorted(machine["cpus"]) == list(range(os.cpu_count())) and machine["interval_ms"] == 1.0
        assert machine["stalls"] == sum(machine["per_cpu"]) and len(machine["per_cpu"]) == os.cpu_count()
        assert " -i 1000 " in run["stall_sampler_command"] and " -a " in run["stall_sampler_command"]
    assert set(run["ratios_lateness"]) == {"p50", "p99", "p999", "max"}
    # the bare transport beside it, and the checks (their verdicts are timing, not asserted)
    assert run["transport"]["backend"] == "local"
    t = run["transport"]
    assert t["rtt_1x1_ms"]["n"] <= 20 and t["rtt_7x4_ms"]["n"] <= 20 and t["bitrate_bps"] == 500_000
    # the ping pair's bus is timed too: no round trip is shorter than its frames' wire time (111 bits at least
    # for an 8-byte frame), which an instant bus would undercut by far
    assert t["rtt_1x1_ms"]["min"] >= 2 * 111 * BIT_NS / 1e6 and t["rtt_7x4_ms"]["min"] >= 11 * 111 * BIT_NS / 1e6
    assert t["rtt_1x1_ms"]["n"] + t["rtt_7x4_ms"]["n"] + t["lost"] >= 2 * 20   # every recorded ping or lost
    assert [c["name"] for c in run["checks"]] == [
        "mean plant period within 1 % of 10 ms", "plant period std/period", "end-to-end latency p99",
        "degraded controller cycles <= reference stalls", "late or unanswered plant cycles <= reference stalls",
        "wake-up lateness p99 <= max(2x reference p99, 0.5 ms)", "cycle wire time within 2 % of the model"]
    assert all(isinstance(c["passed"], bool) for c in run["checks"])
    assert all(run["consistency"].values()), run["consistency"]
    assert math.isclose(run["arbitration"]["under_flood"]["added_by_other_traffic_us"], 540.0)



BIT_NS = 2_000                                                    # 500 kbit/s
PLANT_IDS = (0x120, 0x121, 0x122, 0x123, 0x124, 0x125, 0x12F)    # dbc/vehicle.dbc, PLANT_STATUS last
CTRL_IDS = (0x100, 0x101, 0x108, 0x109)                          # CTRL_STATUS last
MAX_FRAME_NS = 135 * BIT_NS                                       # an 8-byte 11-bit frame, worst-case stuffing


def _trace(run_dir):
    """The broker's trace of a run, frames in order of their start of frame."""
    with np.load(run_dir / "wire_trace.npz") as z:
        rows = [{"q": int(q), "s": int(st), "e": int(e), "id": int(i), "data": bytes(d[:n]), "node": str(node)}
                for q, st, e, i, n, d, node in zip(z["t_queued_ns"], z["t_start_ns"], z["t_end_ns"], z["id"],
                                                   z["dlc"], z["data"], z["node"], strict=True)]
    return sorted(rows, key=lambda r: r["s"])


def _bits(row) -> int:
    return ref_length(Frame(row["id"], dlc=len(row["data"]), data=row["data"]))


def _bursts(rows, ids):
    out, burst = [], []
    for r in rows:
        if r["id"] in ids:
            burst.append(r)
            if r["id"] == ids[-1]:
                if tuple(x["id"] for x in burst) == ids:
                    out.append(burst)
                burst = []
    return out


def _nearest_rank(values, q):
    v = sorted(values)
    return v[max(math.ceil(q * len(v)), 1) - 1]


def _check_wire_time_is_the_model(run_dir, run):
    """Per cycle: each burst's first start of frame to its last end of frame plus the 3-bit intermission, out +
    back, equals the bit times of the frames the bus carried in that time: the burst's own and, where a late
    answer of the controller's was queued during the plant's burst, those 4 frames too."""
    from hil.contract import load_codec

    db = load_codec().db
    rows = _trace(run_dir)
    assert {r["id"] for r in rows} <= set(PLANT_IDS + CTRL_IDS), "nothing else on the unloaded bus"
    plant, ctrl = _bursts(rows, PLANT_IDS), _bursts(rows, CTRL_IDS)
    w0, w1 = run["window"]["start_ns"], run["window"]["end_ns"]
    measured, carried, own = [], [], []
    for k, out in enumerate(plant):
        if not w0 <= out[-1]["s"] <= w1:
            continue
        cycle = db.decode_message(0x12F, out[-1]["data"])["CycleCounter"]
        back = next((b for b in ctrl if b[0]["q"] >= out[-1]["e"]
                     and db.decode_message(0x109, b[-1]["data"])["CycleEcho"] == cycle), None)
        if back is None or (k + 1 < len(plant) and back[-1]["e"] > plant[k + 1][0]["s"]):
            continue
        measured.append(sum(b[-1]["e"] - b[0]["s"] + 3 * BIT_NS for b in (out, back)))
        carried.append(sum(_bits(r) for b in (out, back) for r in rows if b[0]["s"] <= r["s"] <= b[-1]["e"]) * BIT_NS)
        own.append(sum(_bits(r) for r in out + back) * BIT_NS)
    cycles = run["wire"]["cycles"]
    assert len(measured) == cycles["complete"] >= 0.9 * run["plant"]["cycles"]
    with (run_dir / "wire_cycles.csv").open() as f:
        table = list(csv.DictReader(f))
    assert [int(row["wire_ns"]) for row in table] == measured
    assert [int(row["model_exact_ns"]) for row in table] == own
    assert measured == carried, "every cycle's wire time is the model's, to the ns"
    assert cycles["max_rel_deviation"] == 0 and cycles["measured_equals_model_cycles"] == len(measured)
    for key, values in (("wire_ms", measured), ("model_inside_ms", carried), ("model_exact_ms", own)):
        assert cycles[key]["p50"] == round(_nearest_rank(values, 0.5) / 1e6, 6), key
        assert cycles[key]["max"] == round(max(values) / 1e6, 6), key
    # 11 frames of 8 bytes are 111..135 bits each with stuffing: between the unstuffed and the worst case
    assert min(own) >= 11 * 111 * BIT_NS and max(own) <= 11 * 135 * BIT_NS
    assert cycles["worst_case_ms"] == 11 * 135 * BIT_NS / 1e6
    assert run["wire"]["extra_delay"]["worst_extra_us"] == 0   # no other traffic held the bus


def _check_babble_within_the_bound(run_dir, run):
    """While each contract frame waited for the bus, the babblers' frames (nodes of their own) held it for at most
    one maximal frame per babble frame that won the arbitration (of higher priority than the frame then at the
    head of the contract frame's node's queue), plus one (the frame on the wire when it was queued), and at most
    one babble frame that did not win; the babble of higher priority did delay frames (not vacuous)."""
    rows = _trace(run_dir)
    queue = {}   # per node its frames in start order: the head of its queue at t is the next to start after t
    for r in rows:
        queue.setdefault(r["node"], []).append(r)
    load = [r for r in rows if r["id"] not in PLANT_IDS + CTRL_IDS]
    assert {r["id"] for r in load} == {0x0F0, 0x130}
    assert all(r["node"].startswith("babbler-") for r in load)
    starts = [r["s"] for r in load]
    ends = [r["s"] + _bits(r) * BIT_NS for r in load]
    w0, w1 = run["window"]["start_ns"], run["window"]["end_ns"]
    worst, most_higher, checked = 0, 0, 0
    for c in (r for r in rows if r["id"] in PLANT_IDS + CTRL_IDS and w0 <= r["s"] <= w1):
        k = bisect.bisect_left(starts, c["s"]) - 1
        extra = higher = lower = 0
        mine = queue[c["node"]]
        while k >= 0 and ends[k] > c["q"]:
            overlap = min(ends[k], c["s"]) - max(starts[k], c["q"])
            if overlap > 0:
                extra += overlap
                head = next(r for r in mine if r["s"] > starts[k])
                won = load[k]["id"] < head["id"]   # 11-bit data frames: the lower ID wins
                higher, lower = higher + won, lower + (not won)
            k -= 1
        assert extra <= (higher + 1) * MAX_FRAME_NS, (hex(c["id"]), extra, higher)
        assert lower <= 1, (hex(c["id"]), lower)
        worst, most_higher, checked = max(worst, extra), max(most_higher, higher), checked + 1
    assert checked > 0 and most_higher > 0 and worst > MAX_FRAME_NS
    e = run["wire"]["extra_delay"]
    assert e["over_bound"] == 0 and e["worst_extra_us"] <= e["worst_bound_us"] and e["most_lower_ahead"] <= 1
    assert e["frames"] == checked and e["worst_extra_us"] == round(worst / 1e3, 3)
    assert e["max_frame_us"] == MAX_FRAME_NS / 1e3


@pytest.mark.slow
@pytest.mark.browser
def test_a_bench_with_the_browser_load_attaches_chromium_to_the_dashboard(tmp_path):
    from tests.dashboard.browser_env import require_browser

    require_browser()
    out = tmp_path / "bench"
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "bench", "jitter", "--duration", "3", "--warmup", "1",
                           "--bus", "local", "--load", "browser", "--pings", "20", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "private network namespace" in proc.stderr
    report = json.loads((out / "bench.json").read_text())
    plain, loaded = report["runs"]
    assert (plain["label"], loaded["label"]) == ("local", "local+browser")
    assert "browser" not in plain and all(plain["consistency"].values()) and all(loaded["consistency"].values())
    # The page was open and drawing for the whole window (warm-up + window at least), not an idle tab.
    b = loaded["browser"]
    assert b["seconds"] >= 4.0 and b["frames"] > 0
    assert "Browser on the dashboard" in proc.stdout
