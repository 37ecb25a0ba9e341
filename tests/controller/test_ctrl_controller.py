"""Controller supervision (degraded mode), sanitiser, fault flags and the strategy registry."""

import dataclasses
import math
import re
from pathlib import Path

import pytest
from ctrl_testlib import LinearPlant
from hypothesis import given, settings
from hypothesis import strategies as st

from controller_svc.core import STRATEGIES, Controller, ControllerInputs, FaultFlags
from controller_svc.core.config import ControllerParams
from hil.core.types import CtrlMode, SteerModeRequest, Strategy

DEG = math.pi / 180
FRONT, REAR, TORQUE = 30 * DEG, 6 * DEG, 1000.0


def _inputs(**kw):
    base = dict(
        v_x_mps=25.0, a_x_mps2=0.0, a_y_mps2=1.0, yaw_rate_radps=0.05, beta_rad=0.0, delta_sw_rad=20 * DEG,
        delta_sw_rate_radps=0.0, a_x_req_mps2=1.0, steer_mode_req=SteerModeRequest.AUTO,
        wheel_speed_radps=(75.7, 75.7, 75.7, 75.7), mu_est=0.85, steer_actual_rad=(0.016, 0.016, 0.0, 0.0),
        torque_actual_nm=(0.0, 0.0, 0.0, 0.0),
    )
    base.update(kw)
    return ControllerInputs(**base)


def _in_limits(cmd):
    s, t = cmd.steer_rad, cmd.torque_nm
    return (all(math.isfinite(x) for x in s + t) and abs(s[0]) <= FRONT and abs(s[1]) <= FRONT
            and abs(s[2]) <= REAR and abs(s[3]) <= REAR and all(abs(x) <= TORQUE for x in t))


def test_fault_flag_bits_match_dbc_comment():
    dbc = (Path(__file__).resolve().parents[2] / "dbc" / "vehicle.dbc").read_text()
    comment = re.search(r'CM_ SG_ 265 FaultFlags "([^"]*)"', dbc).group(1)
    words = {
        "input E2E invalid": FaultFlags.INPUT_E2E_INVALID, "input timeout": FaultFlags.INPUT_TIMEOUT,
        "allocation fallback": FaultFlags.ALLOCATION_FALLBACK,
        "non-finite output replaced": FaultFlags.NONFINITE_OUTPUT_REPLACED,
        "output clipped": FaultFlags.OUTPUT_CLIPPED, "deadline overrun": FaultFlags.DEADLINE_OVERRUN,
        "parameter commit refused": FaultFlags.PARAM_COMMIT_REFUSED, "inputs held": FaultFlags.INPUTS_HELD,
    }
    for text, flag in words.items():
        bit = int(re.search(rf"bit(\d) {text}", comment).group(1))
        assert flag == 1 << bit


def test_invalid_inputs_are_bridged_two_cycles_then_degrade_with_pass_through():
    c = Controller()
    inp = _inputs()
    for k in range(3):
        _, tel = c.step(inp, k * 10_000_000)
    assert tel.mode is CtrlMode.NORMAL
    c.step(inp, 30_000_000)
    for age in (1, 2):  # one late frame (a VM stall) must not switch yaw control off: held, flagged, aged
        cmd, tel = c.step(inp, (30 + 10 * age) * 1_000_000, inputs_valid=False)
        assert tel.mode is CtrlMode.NORMAL and tel.fault_flags & FaultFlags.INPUTS_HELD
        assert tel.input_age_cycles == age and tel.delta_mz_nm != 0.0
    cmd, tel = c.step(inp, 60_000_000, inputs_valid=False)  # the third invalid cycle in a row degrades
    assert tel.mode is CtrlMode.DEGRADED and not tel.fault_flags & FaultFlags.INPUTS_HELD
    assert tel.input_age_cycles == 0
    i_w = tel.steering_ratio
    assert i_w == pytest.approx(21.5, abs=0.05)
    assert cmd.steer_rad == pytest.approx((20 * DEG / i_w, 20 * DEG / i_w, 0.0, 0.0))
    t_eq = 1830.0 * 1.0 * 0.33 / 4
    assert cmd.torque_nm == pytest.approx((t_eq,) * 4)
    assert tel.delta_mz_nm == 0.0


def test_a_held_cycle_followed_by_valid_inputs_stays_normal_and_the_age_resets():
    c = Controller()
    inp = _inputs()
    for k in range(3):
        c.step(inp, k * 10_000_000)
    _, tel = c.step(inp, 30_000_000, inputs_valid=False)
    assert tel.mode is CtrlMode.NORMAL and tel.input_age_cycles == 1
    _, tel = c.step(inp, 40_000_000)
    assert tel.mode is CtrlMode.NORMAL and tel.input_age_cycles == 0 and not tel.fault_flags
    for age in (1, 2):  # the count starts again after a valid cycle
        _, tel = c.step(inp, (40 + 10 * age) * 1_000_000, inputs_valid=False)
        assert tel.mode is CtrlMode.NORMAL and tel.input_age_cycles == age


def test_hold_cycles_zero_degrades_in_the_same_step():
    params = ControllerParams()
    params = dataclasses.replace(params, supervisor=dataclasses.replace(params.supervisor, hold_cycles=0))
    c = Controller(params)
    inp = _inputs()
    c.step(inp, 0)
    _, tel = c.step(inp, 10_000_000, inputs_valid=False)
    assert tel.mode is CtrlMode.DEGRADED


def test_non_finite_inputs_are_never_held():
    c = Controller()
    inp = _inputs()
    for k in range(3):
        c.step(inp, k * 10_000_000)
    _, tel = c.step(_inputs(yaw_rate_radps=float("inf")), 30_000_000)
    assert tel.mode is CtrlMode.DEGRADED and tel.inputs_nonfinite


@pytest.mark.parametrize("n", [None, 1, 5])
def test_recovery_after_exactly_recovery_cycles_valid_cycles(n):
    params = ControllerParams()
    if n is not None:
        params = dataclasses.replace(params, supervisor=dataclasses.replace(params.supervisor, recovery_cycles=n))
    n = params.supervisor.recovery_cycles
    c = Controller(params)
    inp = _inputs()
    c.step(inp, 0, inputs_valid=False)
    modes = [c.step(inp, (k + 1) * 10_000_000)[1].mode for k in range(n + 1)]
    assert modes == [CtrlMode.DEGRADED] * (n - 1) + [CtrlMode.NORMAL] * 2
    # an invalid cycle during recovery restarts the count (NORMAL bridges two, the third degrades)
    t = (n + 2) * 10_000_000
    for k in range(3):
        c.step(inp, t + k * 10_000_000, inputs_valid=False)
    t += 40_000_000
    modes = [c.step(inp, t + k * 10_000_000)[1].mode for k in range(n - 1)]
    t += n * 10_000_000
    c.step(inp, t, inputs_valid=False)
    modes += [c.step(inp, t + (k + 1) * 10_000_000)[1].mode for k in range(n)]
    assert modes == [CtrlMode.DEGRADED] * (2 * n - 2) + [CtrlMode.NORMAL]


def test_non_finite_input_is_treated_as_invalid():
    c = Controller()
    cmd, tel = c.step(_inputs(yaw_rate_radps=float("nan")), 0)
    assert tel.mode is CtrlMode.DEGRADED and tel.inputs_nonfinite
    assert _in_limits(cmd)


garbage = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(float("nan")),
                    st.just(float("inf")), st.floats(-1e6, 1e6))
quad = st.tuples(garbage, garbage, garbage, garbage)


@settings(max_examples=120, deadline=None)
@given(
    strategy=st.sampled_from(sorted(STRATEGIES)), vx=garbage, ax=garbage, ay=garbage, w=garbage, beta=garbage,
    sw=garbage, swr=garbage, axr=garbage, mu=garbage, ws=quad, sa=quad, ta=quad, valid=st.booleans(),
)
def test_garbage_inputs_never_give_nan_or_out_of_range(strategy, vx, ax, ay, w, beta, sw, swr, axr, mu, ws, sa,
                                                       ta, valid):
    c = Controller(strategy=strategy)
    good = _inputs()
    for k in range(6):  # reach NORMAL first, so the garbage hits the full pipeline when valid=True
        c.step(good, k * 10_000_000)
    bad = _inputs(v_x_mps=vx, a_x_mps2=ax, a_y_mps2=ay, yaw_rate_radps=w, beta_rad=beta, delta_sw_rad=sw,
                  delta_sw_rate_radps=swr, a_x_req_mps2=axr, mu_est=mu, wheel_speed_radps=ws,
                  steer_actual_rad=sa, torque_actual_nm=ta)
    for k in range(2):
        cmd, _tel = c.step(bad, (10 + k) * 10_000_000, inputs_valid=valid)
        assert _in_limits(cmd)


def _plausible_run(strategy, n=300):
    plant = LinearPlant(90 / 3.6, 0.85)
    c = Controller(ControllerParams(), strategy)
    out = []
    for k in range(n):
        t = k * 0.01
        sw = 60 * DEG * math.sin(2 * math.pi * 0.5 * t)
        rate = 60 * DEG * 2 * math.pi * 0.5 * math.cos(2 * math.pi * 0.5 * t)
        inp = plant.inputs(sw, rate, a_x_req=0.3)
        cmd, tel = c.step(inp, k * 10_000_000)
        plant.advance(cmd.steer_rad, cmd.torque_nm)
        out.append((inp, cmd, tel))
    return out


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_every_strategy_steps_finite_and_in_limits(name):
    run = _plausible_run(name)
    assert all(_in_limits(cmd) for _, cmd, _ in run)
    assert all(tel.mode is CtrlMode.NORMAL for _, _, tel in run)
    assert run[-1][2].strategy is STRATEGIES[name].strategy_id


def test_registry_ids_match_shared_enum():
    assert {name: cls.strategy_id for name, cls in STRATEGIES.items()} == {
        "passive": Strategy.PASSIVE, "proposed": Strategy.PROPOSED, "dyn": Strategy.DYN, "mpc": Strategy.MPC}
    c = Controller(strategy=Strategy.MPC)
    assert c.strategy_id is Strategy.MPC
    with pytest.raises(KeyError):
        Controller(strategy="nope")


def test_mpc_steering_is_pass_through_and_it_vectors_torque():
    run = _plausible_run("mpc")
    for inp, cmd, tel in run:
        d = inp.delta_sw_rad / tel.steering_ratio
        assert cmd.steer_rad == pytest.approx((d, d, 0.0, 0.0), abs=1e-12)
        assert tel.qp_status == 1 and tel.mpc_status == 1
    assert max(abs(tel.delta_mz_nm) for _, _, tel in run) > 100.0


def test_passive_applies_no_yaw_moment():
    for inp, cmd, tel in _plausible_run("passive"):
        assert cmd.torque_nm[0] == cmd.torque_nm[1] == cmd.torque_nm[2] == cmd.torque_nm[3]
        assert cmd.torque_nm[0] == pytest.approx(1830.0 * 0.3 * 0.33 / 4)
        d = inp.delta_sw_rad / tel.steering_ratio
        assert cmd.steer_rad == pytest.approx((d, d, 0.0, 0.0), abs=1e-12)
        assert tel.delta_mz_nm == 0.0


def test_allocation_fallback_sets_fault_bit(monkeypatch):
    c = Controller(strategy="proposed")
    monkeypatch.setattr(c._strategy.allocator, "_solve_qp", lambda h, g, lo, hi: (7, 1, None))
    cmd, tel = c.step(_inputs(), 0)
    assert tel.allocation_fallback and FaultFlags.ALLOCATION_FALLBACK in tel.fault_flags
    assert _in_limits(cmd)


def test_non_finite_strategy_output_replaced_and_flagged(monkeypatch):
    c = Controller(strategy="passive")
    from controller_svc.core.strategies import StrategyResult

    monkeypatch.setattr(c._strategy, "compute", lambda ctx: StrategyResult(
        (float("nan"), 1.0, 0.5, -0.5), (float("inf"), 2000.0, 0.0, 0.0), {}, False))
    cmd, tel = c.step(_inputs(), 0)
    assert FaultFlags.NONFINITE_OUTPUT_REPLACED in tel.fault_flags and FaultFlags.OUTPUT_CLIPPED in tel.fault_flags
    assert cmd.steer_rad[0] == pytest.approx(20 * DEG / tel.steering_ratio)
    assert cmd.steer_rad[1] == pytest.approx(FRONT) and cmd.steer_rad[2] == pytest.approx(REAR)
    assert cmd.torque_nm[1] == 1000.0 and math.isfinite(cmd.torque_nm[0])
