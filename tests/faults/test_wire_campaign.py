"""The campaign's faults on the wire of a timed local bus (500 kbit/s), each on a real-time stack of its own: bit
errors on a contract ID, the controller's and the plant's node driven bus-off, a stuck-dominant bus, a babbler above
and one below the contract. Detection, safe state and recovery are asserted against the specified bounds (real
time, so not exactly), the bus facts against what the rules give: ISO 11898-1's TEC arithmetic, the restart-ms of
the broker, and a contract frame's blocking behind a lower-priority babbler bounded by the babbler's frame length,
computed here by tests/test_timed_bus.py's independent encoder. Every process is stopped by its PID."""

from __future__ import annotations

import pytest

from rig.campaign.cases import ALL_CASES, DETECT_WITHIN, MAX_FRAME_BITS, RECOVER_WITHIN, SAFE_WITHIN
from rig.campaign.run import run_case
from tests.test_timed_bus import wire_bits

CASES = {c.name: c for c in ALL_CASES}
BIT_NS = 1e9 / 500_000
RESTART_MS = 100   # the broker's default restart-ms (LocalBrokerProcess leaves it)
# Frames lost outside the fault's window in real time on a shared VM: the campaign's plant runs SCHED_OTHER, and a
# hold of it under a CI worker and a CPU hog cost a bus-off row 12 frames (three cycles' answers) beside it, once
# in four CI runs. At most two cycles' frames (7 + 4 each); a fault that leaks past its window loses more.
LOAD_LOSS = 2 * 11
RT_CYCLE = 1


@pytest.fixture(autouse=True)
def zenoh_ports(monkeypatch):
    from hil.telemetry.session import free_base_port

    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(free_base_port()))


def run(name, tmp_path):
    res, extra = run_case(CASES[name], "realtime", tmp_path, rt=True)
    assert not res.error, res.error
    assert not res.traceback and res.services_kept_running and res.recording_valid
    return res, extra


def assert_reacted(res, side):
    # Within the specified bounds, give or take the one cycle that placing the fault's onset on the plant's cycles
    # by wall-clock time can be off in real time: the SCHED_OTHER plant running behind its pace under a CI worker
    # and a hog showed a safe state at 4 against 3, its detection at 2 as specified (also the restart rows).
    s = res.sides[side]
    assert s["detect"] is not None and s["detect"] <= DETECT_WITHIN + RT_CYCLE, (side, s)
    assert s["safe"] is not None and s["safe"] <= SAFE_WITHIN + RT_CYCLE, (side, s)
    assert s["recover"] is not None and s["recover"] <= RECOVER_WITHIN + RT_CYCLE, (side, s)


def test_the_wire_rows_run_in_real_time_only():
    wire = [c for c in ALL_CASES if c.kind == "wire"]
    assert {c.name for c in wire} == {"bit-errors", "busoff-controller", "busoff-plant", "stuck-dominant",
                                      "saturate-0x050", "saturate-0x7F0"}
    assert all(c.modes == ("realtime",) for c in wire)


@pytest.mark.slow
def test_bit_errors_are_retransmitted_and_nothing_is_lost(tmp_path):
    res, _ = run("bit-errors", tmp_path)
    bus = res.bus
    # A third of VEH_MOTION_1's attempts fail: each one an error frame and a retransmission; every frame arrives.
    assert bus["error_frames"] > 10, bus
    plant = bus["plant_node"]
    assert plant["tec_max"] >= 8 and set(plant["states"]) <= {"active", "warning"}, plant
    assert plant["bus_offs"] == 0 and bus["controller_node"]["tec_max"] == 0
    assert res.lost_outside <= LOAD_LOSS, res.lost_outside


@pytest.mark.slow
@pytest.mark.parametrize(("name", "node", "side"), [("busoff-plant", "plant", "controller"),
                                                    ("busoff-controller", "controller", "plant")])
def test_a_node_driven_bus_off_is_detected_made_safe_and_back_after_its_restart(name, node, side, tmp_path):
    res, _ = run(name, tmp_path)
    n = res.bus[f"{node}_node"]
    if "bus_off" not in n["states"] and res.bus["poll_gap_ms"] >= RESTART_MS:
        # The poller of the broker's nodes (this process, SCHED_OTHER) was held longer than the bus-off lasts: the
        # run shows nothing either way (seen once on CI beside a hog). One more run, in a fresh directory.
        res, _ = run(name, tmp_path / "again")
        n = res.bus[f"{node}_node"]
    assert n["bus_offs"] == 1 and "bus_off" in n["states"] and n["tec_max"] > 255, n
    # Off the bus from the fault until the restart-ms has passed and 128 x 11 recessive bits were seen.
    assert res.bus["fault_ms"] >= RESTART_MS + 128 * 11 * BIT_NS / 1e6, res.bus
    assert res.sustained
    assert_reacted(res, side)
    assert res.lost_outside <= LOAD_LOSS, res.lost_outside


@pytest.mark.slow
@pytest.mark.parametrize(("name", "fault_ms"), [("stuck-dominant", 100.0),     # a stuck-dominant bus
                                                ("saturate-0x050", 500.0)])    # a babbler above the contract
def test_a_fault_that_takes_the_bus_from_both_is_detected_by_both_and_both_recover(name, fault_ms, tmp_path):
    res, _ = run(name, tmp_path)
    assert res.bus["fault_ms"] >= fault_ms
    for side in ("controller", "plant"):
        assert_reacted(res, side)
    assert res.lost_outside <= LOAD_LOSS, res.lost_outside


@pytest.mark.slow
def test_a_babbler_below_the_contract_delays_no_frame_more_than_one_frame(tmp_path):
    res, _ = run("saturate-0x7F0", tmp_path)
    bus = res.bus
    # Every contract ID sent during the babble (the plant, SCHED_OTHER here, may miss cycles on a loaded machine:
    # it and the recorder take in the babbler's 4000 frames a second).
    assert len(bus["by_id"]) == 11 and not bus["log_truncated"], bus
    # Blocked at most by the one babbler frame on the wire when the frame was queued: 0x7F0 with 8 zero bytes.
    assert 0 < bus["worst_block_ns"] <= wire_bits(0x7F0, bytes(8)) * BIT_NS + 1, bus
    assert wire_bits(0x7F0, bytes(8)) <= MAX_FRAME_BITS
    assert res.lost_outside == 0
    assert res.verdict == "met", res.failures
