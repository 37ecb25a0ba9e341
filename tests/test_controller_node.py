"""The controller node: per-cycle input validity, degraded mode and recovery, calibration at cycle boundaries."""

import math

import pytest

from controller_svc.core.config import SupervisorParams
from controller_svc.core.controller import Controller
from controller_svc.core.types import FaultFlags
from controller_svc.node import ControllerNode, inputs_from_messages
from controller_svc.params.store import ParameterStore
from hil.contract import load_codec
from hil.core.codec import RxMonitor, RxStatus
from hil.core.types import CtrlMode, SteerModeRequest
from plant_svc.core.manoeuvres import get_scenario
from plant_svc.core.plant import Plant
from plant_svc.node import PlantNode


def plant_node():
    node = PlantNode(Plant(scenario=get_scenario("hdlc"), seed=3), load_codec())
    node.start(scenario=get_scenario("hdlc"), entry_speed_mps=20.0, noise=True)
    return node


def status_of(frames):
    rx = RxMonitor(load_codec(), ["CTRL_STATUS"])
    result = rx.feed(*frames[-1], 0)
    assert result.status is RxStatus.OK
    return result.values


def feed_cycle(ctrl, frames, drop=None, corrupt=None):
    out = None
    for i, (frame_id, data) in enumerate(frames):
        if i == drop:
            continue
        if i == corrupt:
            data = bytes([data[0] ^ 0x55]) + data[1:]
        out = ctrl.on_frame(frame_id, data, 0) or out
    return out


def test_inputs_from_messages_converts_units():
    values = {
        "VEH_MOTION_1": {"VehSpeed": 25.0, "LongAccel": 0.5, "LatAccel": -1.0},
        "VEH_MOTION_2": {"YawRate": 57.29577951308232, "Sideslip": -1.0, "RoadMuEst": 0.6},
        "DRIVER_INPUT": {"SteerWheelAngle": 90.0, "SteerWheelRate": -180.0, "AccelReq": 1.5, "SteerModeReq": 2},
        "WHEEL_SPEEDS": {f"WhlSpd_{w}": 75.0 for w in ("FL", "FR", "RL", "RR")},
        "STEER_FB": {"StrAct_FL": 3.0, "StrAct_FR": 3.0, "StrAct_RL": -1.0, "StrAct_RR": -1.0},
        "TORQUE_FB": {f"TrqAct_{w}": 100.0 for w in ("FL", "FR", "RL", "RR")},
    }
    i = inputs_from_messages(values)
    assert i.yaw_rate_radps == pytest.approx(1.0)
    assert i.beta_rad == pytest.approx(-math.pi / 180)
    assert i.delta_sw_rad == pytest.approx(math.pi / 2) and i.delta_sw_rate_radps == pytest.approx(-math.pi)
    assert i.steer_mode_req is SteerModeRequest.OBLIQUE
    assert i.steer_actual_rad[2] == pytest.approx(-math.pi / 180)


def test_answers_each_complete_cycle_with_the_echo():
    plant = plant_node()
    ctrl = ControllerNode(Controller(strategy="proposed"), load_codec(), ParameterStore())
    for k in range(3):
        frames = feed_cycle(ctrl, plant.sensor_frames())
        codec = load_codec()
        assert [codec.by_id[f].name for f, _ in frames] == [s.name for s in codec.sent_by("CONTROLLER")]
        status = status_of(frames)
        assert status["CycleEcho"] == k and status["CtrlMode"] == CtrlMode.NORMAL
        for frame_id, data in frames:
            plant.on_frame(frame_id, data)
        plant.advance()


def _run_with_faults(fault, bad_cycles, n=14):
    plant = plant_node()
    ctrl = ControllerNode(Controller(strategy="proposed"), load_codec())
    modes, flags = [], []
    for k in range(n):
        kwargs = {fault: 2} if k in bad_cycles else {}
        frames = feed_cycle(ctrl, plant.sensor_frames(), **kwargs)
        status = status_of(frames)
        modes.append(CtrlMode(int(status["CtrlMode"])))
        flags.append(FaultFlags(int(status["FaultFlags"])))
        for frame_id, data in frames:
            plant.on_frame(frame_id, data)
        plant.advance()
    return modes, flags


@pytest.mark.parametrize("fault", ["drop", "corrupt"])
def test_one_missing_or_bad_input_frame_is_bridged_on_the_last_valid_inputs(fault):
    modes, flags = _run_with_faults(fault, {3})
    # Yaw control stays on: both invalid cycles are held and flagged, nothing degrades.
    assert modes == [CtrlMode.NORMAL] * len(modes)
    expected_flag = FaultFlags.INPUT_TIMEOUT if fault == "drop" else FaultFlags.INPUT_E2E_INVALID
    assert flags[3] & expected_flag and flags[3] & FaultFlags.INPUTS_HELD
    # Cycle 4's copy of that message carries an alive counter two steps on from the last good one: a
    # counter jump, so cycle 4 is invalid too (its values are still never used); valid again from cycle 5.
    assert flags[4] & FaultFlags.INPUT_E2E_INVALID and flags[4] & FaultFlags.INPUTS_HELD
    assert not flags[5] and not flags[2]


@pytest.mark.parametrize("fault", ["drop", "corrupt"])
def test_a_lasting_input_fault_degrades_on_the_third_cycle_and_recovers_on_the_nth_valid_cycle(fault):
    n = SupervisorParams().recovery_cycles
    modes, flags = _run_with_faults(fault, {3, 4, 5})
    assert modes[:5] == [CtrlMode.NORMAL] * 5 and flags[3] & flags[4] & FaultFlags.INPUTS_HELD
    assert modes[5] is CtrlMode.DEGRADED and not flags[5] & FaultFlags.INPUTS_HELD
    # Cycle 6 is invalid (the counter jump after the fault); valid from 7: NORMAL on the n-th valid cycle (6 + n).
    assert modes[6:6 + n] == [CtrlMode.DEGRADED] * n and modes[6 + n] is CtrlMode.NORMAL
    assert not flags[6 + n] & (FaultFlags.INPUT_E2E_INVALID | FaultFlags.INPUT_TIMEOUT | FaultFlags.INPUTS_HELD)


def test_deadline_cycles_hold_two_cycles_then_degrade_with_the_timeout_flag():
    plant = plant_node()
    ctrl = ControllerNode(Controller(strategy="proposed"), load_codec())
    feed_cycle(ctrl, plant.sensor_frames())
    statuses = [status_of(ctrl.on_deadline(15_000_000 + k * 10_000_000)) for k in range(3)]
    assert [s["CycleEcho"] for s in statuses] == [1, 2, 3]
    assert all(FaultFlags(int(s["FaultFlags"])) & FaultFlags.INPUT_TIMEOUT for s in statuses)
    assert [s["CtrlMode"] for s in statuses] == [CtrlMode.NORMAL, CtrlMode.NORMAL, CtrlMode.DEGRADED]


def test_calibration_commits_at_the_cycle_boundary_and_the_status_reports_the_version():
    plant = plant_node()
    store = ParameterStore()
    ctrl = ControllerNode(Controller(store.snapshot(), "proposed"), load_codec(), store)
    name = next(s.name for s in store.specs() if s.name.startswith("smc.") and "lambda" in s.name)
    v0 = store.version
    first = status_of(feed_cycle(ctrl, plant.sensor_frames()))
    assert first["ParamVersion"] == v0
    spec = store.spec(name)
    new_value = min(spec.max, spec.default + 10 * spec.step)
    store.stage(name, new_value)
    assert ctrl.controller.params == store.snapshot()  # staged, not yet applied
    second = status_of(feed_cycle(ctrl, plant.sensor_frames()))
    assert second["ParamVersion"] == (v0 + 1) % 65536
    assert store.get(name) == new_value
    assert ctrl.controller.params == store.snapshot()


def test_after_a_long_silence_the_first_cycle_back_resynchronises_instead_of_counting_jumps():
    plant = plant_node()
    ctrl = ControllerNode(Controller(strategy="proposed"), load_codec())
    feed_cycle(ctrl, plant.sensor_frames(), )
    plant.advance()
    for k in range(20):  # 200 ms with no plant frames: the controller runs on its deadline timer
        ctrl.on_deadline(10_000_000 * (k + 2))
        plant.sensor_frames()  # produced but never delivered
        plant.advance()
    n = SupervisorParams().recovery_cycles
    modes = []
    for _ in range(n + 1):
        frames = feed_cycle(ctrl, plant.sensor_frames())
        modes.append(CtrlMode(int(status_of(frames)["CtrlMode"])))
        plant.advance()
    assert ctrl.rx.error_totals()["counter_jump"] == 0
    assert modes == [CtrlMode.DEGRADED] * (n - 1) + [CtrlMode.NORMAL] * 2  # normal on the n-th valid cycle


def test_a_step_over_its_compute_budget_is_flagged_only_where_a_budget_is_set():
    ticks = iter(range(0, 10**12, 7_000_000))  # every clock read 7 ms later: each step "takes" 7 ms
    for budget, expect in ((5000.0, True), (None, False)):
        plant = plant_node()
        ctrl = ControllerNode(Controller(strategy="proposed"), load_codec(), perf_ns=lambda: next(ticks),
                              compute_budget_us=budget)
        status = status_of(feed_cycle(ctrl, plant.sensor_frames()))
        assert bool(FaultFlags(int(status["FaultFlags"])) & FaultFlags.DEADLINE_OVERRUN) is expect
        assert ctrl.overruns == int(expect)
