"""Parameter store: validation, atomic commit, versioning, pages, JSON, thread safety."""

import json
import threading

import pytest

from controller_svc.core.config import SmcParams
from controller_svc.params import ParameterError, ParameterStore, parameter_specs


def test_every_parameter_has_metadata_and_a_stable_index():
    specs = parameter_specs()
    assert [s.index for s in specs] == list(range(len(specs)))
    assert len({s.name for s in specs}) == len(specs)
    for s in specs:
        assert s.unit and s.description and s.min <= s.default <= s.max and s.step > 0
    names = {s.name for s in specs}
    for required in ("smc.c_yaw_rate_weight_s_per_deg", "smc.boundary_layer_phi", "feedforward.rho1",
                     "tyre.linear_zone_threshold", "allocation.w1_force_per_kn2", "mpc.q_yaw_rate",
                     "steering_ratio.yaw_gain_target_1ps", "vehicle.tyre_radius_m", "motor.peak_power_w"):
        assert required in names
    assert parameter_specs()[0].name == "vehicle.mass_kg"


def test_out_of_range_wrong_type_unknown_are_refused_clearly():
    st = ParameterStore()
    with pytest.raises(ParameterError, match=r"smc\.reaching_gain_lambda_1ps: 120 is out of range \[0\.0, 99\.0\] 1/s"):
        st.stage("smc.reaching_gain_lambda_1ps", 120)
    with pytest.raises(ParameterError, match="not a number"):
        st.stage("smc.reaching_gain_lambda_1ps", "10")
    with pytest.raises(ParameterError, match="not an integer"):
        st.stage("mpc.prediction_horizon", 20.5)
    with pytest.raises(ParameterError, match="unknown parameter"):
        st.stage("smc.nope", 1.0)
    with pytest.raises(ParameterError, match="not finite"):
        st.stage("smc.boundary_layer_phi", float("nan"))
    assert st.staged() == {} and st.version == 0


def test_commit_is_atomic_and_bumps_version():
    st = ParameterStore()
    st.stage("smc.reaching_gain_lambda_1ps", 12.0)
    st.stage("mpc.control_horizon", 30)  # > prediction horizon 20: the block's cross check refuses it
    before = st.snapshot()
    res = st.commit()
    assert not res.applied and "control_horizon" in res.error and res.version == 0
    assert st.snapshot() is before and st.get("smc.reaching_gain_lambda_1ps") == 10.0
    st.stage("smc.reaching_gain_lambda_1ps", 12.0)
    st.stage("smc.switching_gain_epsilon_1ps", 0.4)
    res = st.commit()
    assert res.applied and res.version == 1 and set(res.changed) == {
        "smc.reaching_gain_lambda_1ps", "smc.switching_gain_epsilon_1ps"}
    assert st.block(SmcParams) == SmcParams(reaching_gain_lambda_1ps=12.0, switching_gain_epsilon_1ps=0.4)
    assert st.commit().applied is False and st.version == 1  # nothing staged: no bump


def test_version_wraps_at_16_bits():
    st = ParameterStore()
    st._version = 0xFFFF
    st.stage("smc.boundary_layer_phi", 0.02)
    assert st.commit().version == 0


def test_pages_copy_revert_diff():
    st = ParameterStore()
    st.stage("feedforward.rho1", 0.7)
    st.commit()
    assert st.diff() == {"feedforward.rho1": (0.7, 0.5)}
    st.revert("feedforward.rho1")
    st.commit()
    assert st.diff() == {} and st.get("feedforward.rho1") == 0.5
    st.stage("feedforward.rho1", 0.9)
    st.commit()
    st.copy_working_to_reference()
    assert st.diff() == {} and st.get("feedforward.rho1", page="reference") == 0.9
    st.stage("feedforward.rho1", 0.3)
    st.commit()
    st.copy_reference_to_working()
    assert st.get("feedforward.rho1") == 0.3  # staged only
    st.commit()
    assert st.get("feedforward.rho1") == 0.9 and st.snapshot().feedforward.rho1 == 0.9


def test_json_round_trip(tmp_path):
    st = ParameterStore()
    st.stage("vehicle.mass_kg", 1900.0)
    st.stage("mpc.prediction_horizon", 25)
    st.commit()
    path = tmp_path / "cal.json"
    st.save_json(path)
    other = ParameterStore()
    assert other.load_json(path) == len(parameter_specs())
    other.commit()
    assert other.values() == st.values() and other.snapshot() == st.snapshot()
    assert isinstance(other.get("mpc.prediction_horizon"), int)


@pytest.mark.parametrize("content", [
    "{not json",
    json.dumps({"format": "other", "parameters": {}}),
    json.dumps({"format": "hil4ws-controller-params", "parameters": {"smc.nope": 1}}),
    json.dumps({"format": "hil4ws-controller-params", "parameters": {"vehicle.mass_kg": 1900.0,
                                                                     "smc.boundary_layer_phi": -1}}),
    json.dumps({"format": "hil4ws-controller-params", "parameters": {"mpc.control_horizon": 40}}),
])
@pytest.mark.parametrize("page", ["working", "reference"])
def test_bad_json_changes_nothing(tmp_path, content, page):
    st = ParameterStore()
    path = tmp_path / "bad.json"
    path.write_text(content)
    before = (st.values(), st.values("reference"), st.staged(), st.version)
    with pytest.raises(ParameterError):
        st.load_json(path, page=page)
    assert (st.values(), st.values("reference"), st.staged(), st.version) == before


def test_thread_safety_smoke():
    st = ParameterStore()
    errors = []
    stop = threading.Event()

    def writer(name, values):
        try:
            while not stop.is_set():
                for v in values:
                    st.stage(name, v)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=("smc.reaching_gain_lambda_1ps", (5.0, 15.0))),
               threading.Thread(target=writer, args=("smc.switching_gain_epsilon_1ps", (0.2, 0.5)))]
    for t in threads:
        t.start()
    seen = set()
    try:
        for _ in range(2000):
            st.commit()
            snap = st.snapshot()
            seen.add(snap.smc.reaching_gain_lambda_1ps)
            assert snap.smc.reaching_gain_lambda_1ps in (10.0, 5.0, 15.0)
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not errors and seen & {5.0, 15.0}
