"""The fault campaign against the live stack: each fault's specified behaviour, measured on the bus.

Every run starts its own stack on private local buses (unique channels, filesystem sockets) and stops every process
it started, by PID, in a finally block, even when the run fails. Readiness is by handshake (READY lines, the plant's
first frames), never a fixed sleep. Lockstep runs are deterministic, so their latencies are asserted exactly; real-time
runs are asserted against the specified bounds."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from controller_svc.core.config import SupervisorParams
from hil_cli.main import main
from rig.campaign.cases import ALL_CASES, DETECT_WITHIN, RECOVER_WITHIN, SAFE_WITHIN
from rig.campaign.judge import Result
from rig.campaign.report import timeline_png
from rig.campaign.run import run_case
from tests.conftest import ROOT
from tests.faults.test_wire_campaign import assert_reacted

CASES = {c.name: c for c in ALL_CASES}


@pytest.fixture(autouse=True)
def zenoh_ports(monkeypatch):
    from hil.telemetry.session import free_base_port

    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(free_base_port()))


def run(name, mode, tmp_path):
    res, extra = run_case(CASES[name], mode, tmp_path, rt=True)
    assert not res.error, res.error
    return res, extra


def assert_common(res):
    """What every fault must leave intact."""
    assert not res.traceback, "a traceback reached an output"
    assert res.services_kept_running
    assert res.recording_valid
    assert res.lost_outside == 0


@pytest.mark.slow
def test_corrupt_sensor_crc_lockstep(tmp_path):
    res, extra = run("crc", "lockstep", tmp_path)
    assert (res.onset, res.clear) == (100, 150)
    # flagged in the onset cycle, held for two cycles, DEGRADED in the third; after the window one frame resyncs
    # the counter (COUNTER_JUMP), then NORMAL on the n-th valid cycle: 1 + (n - 1) cycles after the fault cleared
    n = SupervisorParams().recovery_cycles
    assert (res.detect, res.safe, res.recover) == (1, 3, n)
    ctrl = extra["main"].ctrl
    assert all(ctrl[c][0] == 2 for c in range(102, 151))                 # DEGRADED throughout
    assert ctrl[100][1] & 0x81 == 0x81 and ctrl[101][1] & 0x81 == 0x81   # E2E invalid + held
    assert res.sides["plant"]["detect"] is None                          # the plant never saw a fault
    assert_common(res)
    assert res.verdict == "met"


@pytest.mark.slow
def test_frozen_counter_and_nan_value_lockstep(tmp_path):
    for name in ("counter-freeze", "value-nan"):
        res, _ = run(name, "lockstep", tmp_path)
        assert res.detect == 1 and res.safe == 3 and res.recover <= RECOVER_WITHIN, (name, res)
        assert_common(res)
        assert res.verdict == "met", (name, res.failures)


@pytest.mark.slow
def test_command_silence_lockstep_plant_goes_safe_in_the_third_cycle(tmp_path):
    res, extra = run("command-silence", "lockstep", tmp_path)
    assert (res.onset, res.clear) == (100, 106)
    assert res.sides["plant"]["detect"] == 1          # COMMAND_HELD for the first interval without an answer
    assert res.sides["plant"]["safe"] == 3            # hold 2, safe in the 3rd
    # the first answer after the silence resyncs the alive counters (COUNTER_JUMP: one more held interval), the
    # next one ends the safe state
    assert res.sides["plant"]["recover"] == 1
    plant = extra["main"].plant
    assert [plant[c][0] for c in range(100, 106)] == [1, 1, 2, 2, 2, 2]   # RUNNING, RUNNING, SAFE...
    assert_common(res)
    assert res.verdict == "met"


@pytest.mark.slow
def test_babble_is_no_fault_for_anyone_lockstep(tmp_path):
    res, extra = run("babble", "lockstep", tmp_path)
    assert len(extra["actions"]) > 2000             # the babbler really talked (50 frames per cycle)
    assert res.false_alarms == 0
    assert res.sides["controller"]["detect"] is None and res.sides["plant"]["detect"] is None
    assert_common(res)
    assert res.verdict == "met"


@pytest.mark.slow
def test_random_drops_are_each_flagged_lockstep(tmp_path):
    res, extra = run("drop-50pct", "lockstep", tmp_path)
    ctrl = extra["main"].ctrl
    dropped = {a["cycle"] for a in extra["actions"]}
    assert 15 < len(dropped) < 35
    # every cycle that lost its VEH_MOTION_1 is flagged in that same cycle (INPUT_TIMEOUT or DEGRADED)
    assert all(ctrl[c][1] & 0x02 or ctrl[c][0] == 2 for c in dropped)
    assert res.detect == 1 and res.safe <= SAFE_WITHIN and res.recover <= RECOVER_WITHIN
    assert_common(res)


@pytest.mark.slow
def test_sensor_silence_realtime(tmp_path):
    res, _ = run("sensor-silence", "realtime", tmp_path)
    # the deadline timer answers every 10 ms without a plant: held, held, DEGRADED
    assert res.detect <= DETECT_WITHIN and res.safe <= SAFE_WITHIN and res.recover <= RECOVER_WITHIN
    assert not res.traceback and res.services_kept_running and res.recording_valid
    assert res.lost_outside <= 2, "real time on a shared VM: at most a stall's worth"


@pytest.mark.slow
def test_kill_and_restart_the_controller_realtime(tmp_path):
    res, _ = run("kill-controller", "realtime", tmp_path)
    assert res.sustained                                # the restart took far more than 3 cycles
    plant = res.sides["plant"]
    assert plant["detect"] <= DETECT_WITHIN and plant["safe"] <= SAFE_WITHIN
    assert plant["recover"] <= RECOVER_WITHIN       # the restarted controller answers at once
    assert not res.traceback and res.services_kept_running and res.recording_valid


@pytest.mark.slow
def test_kill_and_restart_the_controller_lockstep(tmp_path):
    """A lockstep plant waits for each answer: the restart costs the cycles it ran without one (seen on the bus),
    each held and flagged, and the new controller answers the next."""
    res, _ = run("kill-controller", "lockstep", tmp_path)
    assert res.onset is not None and res.clear > res.onset, (res.onset, res.clear)   # some cycles went unanswered
    plant = res.sides["plant"]
    assert plant["detect"] == 1 and plant["recover"] <= RECOVER_WITHIN and plant["false_alarms"] == 0
    assert res.lost_outside == 0 and res.verdict == "met", res.failures
    assert not res.traceback and res.services_kept_running and res.recording_valid


@pytest.mark.slow
@pytest.mark.parametrize("name", ["restart-broker", "restart-hub"])
def test_a_restarted_bus_is_detected_made_safe_and_every_client_reconnects_realtime(name, tmp_path):
    res, _ = run(name, "realtime", tmp_path)
    assert res.services_kept_running, "a service did not survive the restart"
    assert res.recording_valid, "the recorder did not survive the restart"
    assert res.sustained, "the outage should outlast the hold"
    # judged on the services' own per-cycle records: the bus carried nothing during the outage. The onset is placed
    # on the cycles by wall-clock time, as on the wire rows: an idle CI run had the controller safe at 4 against 3.
    for side in ("controller", "plant"):
        assert_reacted(res, side)
    assert not res.traceback


def assert_loop_untouched(res):
    """A fault of a service around the loop: in lockstep no cycle may react, nothing may be lost."""
    assert not res.traceback, "a traceback reached an output"
    assert res.services_kept_running
    assert res.lost_outside == 0
    if res.mode == "lockstep":
        assert res.false_alarms == 0 and all(s["detect"] is None for s in res.sides.values()), res.sides


@pytest.mark.slow
def test_a_full_recorder_disk_is_reported_and_leaves_the_loop_alone_lockstep(tmp_path):
    res, _ = run_case(CASES["recorder-disk-full"], "lockstep", tmp_path, rt=True)
    if res.error.startswith("cannot mount"):
        if os.environ.get("CI"):
            pytest.fail(res.error)
        pytest.skip(res.error)
    assert not res.error, res.error
    assert_loop_untouched(res)
    assert "No space left on device" in res.message and "hil mcap recover" in res.message
    assert res.recording_valid, "the file on the full disk did not recover"
    assert res.verdict == "met", res.failures


@pytest.mark.slow
def test_a_restarted_zenoh_peer_gets_telemetry_again_and_the_loop_never_notices_realtime(tmp_path):
    res, _ = run("restart-zenoh-peer", "realtime", tmp_path)
    assert_loop_untouched(res)
    assert res.recording_valid
    assert "controller telemetry back at the restarted peer" in res.message, res.failures


@pytest.mark.slow
def test_malformed_calibration_requests_are_each_refused_and_change_nothing_lockstep(tmp_path):
    from rig.campaign.services import malformed

    res, extra = run("calibration-malformed", "lockstep", tmp_path)
    assert_loop_untouched(res)
    answers = extra["answers"]
    assert [a["request"] for a in answers] == [w for w, _, _ in malformed()]
    assert all(a["reply"] not in (None, "accepted") for a in answers), answers
    by = {a["request"]: a["reply"] for a in answers}
    assert "unknown parameter 'no.such_parameter'" in by["an unknown parameter"]
    assert "not finite" in by["NaN"] and "out of range" in by["out of range"]
    assert "outside the parameter directory" in by["a save outside the parameter folder"]
    assert "outside the parameter directory" in by["a load from outside the parameter folder"]
    assert not (tmp_path / "escaped.json").exists()
    assert res.recording_valid and res.verdict == "met", res.failures


@pytest.mark.parametrize("name", ["bad-params-json", "bad-params-unknown", "bad-dbc", "bad-mcap-replay"])
def test_bad_files_at_start_up_give_a_message_and_exit_2(name, tmp_path):
    res, _ = run_case(CASES[name], "startup", tmp_path)
    assert res.exit_code == 2, res
    assert res.message and not res.traceback, res.message
    assert res.verdict == "met"


def test_inject_refuses_bad_specs_with_exit_2(capsys):
    assert main(["inject", "--fault", "drop:0x999:5%", "--service-channel", "x"]) == 2
    assert "0x999 is not a message of the DBC" in capsys.readouterr().err
    assert main(["inject", "--service-channel", "x"]) == 2
    assert "at least one --fault" in capsys.readouterr().err


def test_inject_help_lists_every_fault():
    out = subprocess.run([sys.executable, "-m", "hil_cli", "inject", "--help"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60).stdout
    for kind in ("drop", "silence", "delay", "crc", "freeze", "skip", "dlc", "value", "unknown", "babble"):
        assert f"  {kind}" in out, kind


def test_campaign_writes_markdown_json_and_png(tmp_path):
    out = tmp_path / "camp"
    assert main(["campaign", "--only", "bad-params-json", "--out", str(out)]) == 0
    doc = json.loads((out / "campaign.json").read_text())
    assert [r["name"] for r in doc["results"]] == ["bad-params-json"]
    assert "| bad-params-json |" in (out / "campaign.md").read_text()
    res = Result("x", "lockstep", "x", "bus", onset=1, clear=3)
    from rig.campaign.judge import Timeline

    timeline_png(res, {"main": Timeline(ctrl={0: (1, 0), 1: (2, 1)}, plant={0: (1, 0)})}, tmp_path / "x.png")
    assert (tmp_path / "x.png").stat().st_size > 1000
