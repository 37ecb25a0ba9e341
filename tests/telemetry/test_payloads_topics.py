"""Topic table consistency, payload encode/decode identity, rejection of malformed payloads."""

import dataclasses
import math
import re
from pathlib import Path

import msgspec
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from controller_svc.core.types import ControllerTelemetry, FaultFlags
from hil.core.types import CtrlMode, Manoeuvre, PlantMode, Strategy
from hil.telemetry import payloads as p
from hil.telemetry import topics as T

ROOT = Path(__file__).resolve().parents[2]
STRUCTS = [p.PlantState, p.ControllerState, p.Health, p.Event, p.RunRequest, p.RunReply, p.CalibListReply,
           p.CalibGetRequest, p.CalibGetReply, p.CalibSetRequest, p.CalibSetReply, p.CalibPageRequest,
           p.CalibPageReply, p.CalibFileRequest, p.CalibFileReply, p.CalibError, p.StrategyRequest, p.StrategyReply,
           p.RunInfo, p.CalibChange, p.RecorderRequest, p.RecorderStatus, p.RecorderReply, p.ReplayRequest,
           p.ReplayStatus, p.ReplayReply]


def test_every_topic_key_is_unique_and_well_formed():
    keys = [t.key for t in T.TOPICS]
    assert len(keys) == len(set(keys))
    for t in T.TOPICS:
        assert re.fullmatch(r"hil(/[a-z_{}]+)+", t.key), t.key
        assert T.BY_NAME[t.name] is t


def test_every_payload_starts_with_a_publisher_timestamp():
    for t in T.TOPICS:
        for typ in (t.payload, t.reply):
            if typ is not None:
                assert msgspec.structs.fields(typ)[0].name == "timestamp_ns", typ


def test_qos_rules():
    for t in T.TOPICS:
        if t.kind is T.Kind.STATE:
            assert t.rate_hz == 100.0 and t.congestion == zenoh.CongestionControl.DROP
        else:
            assert t.congestion == zenoh.CongestionControl.BLOCK, t.name
    assert T.HEALTH.rate_hz == 1.0
    assert {op for op in T.CALIB_OPS} == {"list", "get", "set", "page", "save", "load"}
    assert all(t.key.startswith("hil/controller/calib/") for t in T.CALIB_OPS.values())


def test_topic_rules_are_enforced():
    with pytest.raises(ValueError, match="DROP"):
        T.Topic(name="x", key="hil/x", kind=T.Kind.RELIABLE, rate_hz=1.0, payload=p.Health,
                congestion=zenoh.CongestionControl.DROP)
    with pytest.raises(ValueError, match="rate"):
        T.Topic(name="x", key="hil/x", kind=T.Kind.STATE, rate_hz=None, payload=p.PlantState)
    with pytest.raises(ValueError, match="reply"):
        T.Topic(name="x", key="hil/x", kind=T.Kind.QUERY, rate_hz=None, payload=p.RunRequest)


def test_templated_keys():
    assert T.HEALTH.key_for("plant") == "hil/plant/health"
    assert T.EVENTS.key_for("*") == "hil/*/events"
    with pytest.raises(ValueError):
        T.HEALTH.key_for(None)
    with pytest.raises(ValueError):
        T.HEALTH.key_for("a/b")
    with pytest.raises(ValueError):
        T.PLANT_STATE.key_for("plant")


def test_controller_state_carries_every_controller_telemetry_field():
    cs = {f.name: f for f in msgspec.structs.fields(p.ControllerState)}
    for f in dataclasses.fields(ControllerTelemetry):
        assert f.name in cs, f"ControllerState lacks ControllerTelemetry.{f.name}"
    assert set(cs) - {f.name for f in dataclasses.fields(ControllerTelemetry)} == set(p.CONTROLLER_EDGE_FIELDS)


def _telemetry():
    vals = {}
    for i, f in enumerate(dataclasses.fields(ControllerTelemetry)):
        t = f.type
        if f.name == "mode":
            vals[f.name] = CtrlMode.DEGRADED
        elif f.name == "strategy":
            vals[f.name] = Strategy.MPC
        elif f.name == "fault_flags":
            vals[f.name] = FaultFlags.OUTPUT_CLIPPED | FaultFlags.INPUT_TIMEOUT
        elif t in ("Quad",):
            vals[f.name] = (i + 0.1, i + 0.2, i + 0.3, i + 0.4)
        elif t == "bool":
            vals[f.name] = i % 2 == 0
        elif t == "int":
            vals[f.name] = i
        else:
            vals[f.name] = i + 0.5
    return ControllerTelemetry(**vals)


def test_controller_state_from_telemetry_copies_by_name():
    tel = _telemetry()
    msg = p.controller_state_from(tel, timestamp_ns=5, cycle=7, param_version=3, compute_time_us=12.5,
                                  steer_cmd_rad=(0.1, 0.1, -0.02, -0.02), torque_cmd_nm=(1, 2, 3, 4))
    back = p.decode(p.encode(msg), p.ControllerState)
    for f in dataclasses.fields(tel):
        got, want = getattr(back, f.name), getattr(tel, f.name)
        assert got == want, f.name
    assert back.fault_flags == int(FaultFlags.OUTPUT_CLIPPED | FaultFlags.INPUT_TIMEOUT)
    assert back.torque_cmd_nm == (1.0, 2.0, 3.0, 4.0) and back.cycle == 7


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
quad = st.tuples(finite, finite, finite, finite)
i64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
u64 = st.integers(min_value=0, max_value=2**63 - 1)


def _strategy_for(struct):
    overrides = {float: finite, int: i64, p.Quad: quad, p.Hist: st.lists(u64, max_size=12).map(tuple),
                 str: st.text(max_size=20), bool: st.booleans()}
    return st.builds(struct, **{
        f.name: (st.sampled_from(list(f.type)) if isinstance(f.type, type) and issubclass(f.type, int)
                 and f.type not in (int, bool) else overrides.get(f.type, st.from_type(f.type)))
        for f in msgspec.structs.fields(struct)
    })


@settings(max_examples=100, deadline=None)
@given(_strategy_for(p.PlantState))
def test_plant_state_roundtrip(msg):
    assert p.decode(p.encode(msg), p.PlantState) == msg


@settings(max_examples=100, deadline=None)
@given(_strategy_for(p.ControllerState))
def test_controller_state_roundtrip(msg):
    assert p.decode(p.encode(msg), p.ControllerState) == msg


@settings(max_examples=100, deadline=None)
@given(_strategy_for(p.Health), _strategy_for(p.Event))
def test_health_event_roundtrip(h, e):
    assert p.decode(p.encode(h), p.Health) == h
    assert p.decode(p.encode(e), p.Event) == e


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(min_size=1, max_size=30), st.one_of(finite, i64), max_size=10), u64)
def test_calib_set_roundtrip(values, ts):
    msg = p.CalibSetRequest(timestamp_ns=ts, values=values)
    assert p.decode(p.encode(msg), p.CalibSetRequest) == msg


def test_nan_survives_the_wire():
    h = p.Health(timestamp_ns=1, service="x", window_s=1.0, cycle=0, period_mean_us=math.nan, period_jitter_us=0.0,
                 period_max_us=0.0, late_cycles=0, overruns=0, latency_us=math.nan, bus_load_pct=0.0,
                 frames_rx_per_s=0.0, frames_tx_per_s=0.0, e2e_errors=0, timeouts=0)
    assert math.isnan(p.decode(p.encode(h), p.Health).latency_us)


def _plant(**kw):
    base = dict(timestamp_ns=1, cycle=2, t_ns=3, x_m=0.0, y_m=0.0, psi_rad=0.0, v_x_mps=25.0, v_y_mps=0.0,
                yaw_rate_radps=0.0, beta_rad=0.0, a_x_mps2=0.0, a_y_mps2=0.0, roll_rad=0.0,
                steer_actual_rad=p.ZERO4, wheel_speed_radps=p.ZERO4, torque_actual_nm=p.ZERO4, delta_sw_rad=0.0,
                delta_sw_rate_radps=0.0, a_x_req_mps2=0.0, preview_x_m=0.0, preview_y_m=0.0, cone_strikes=0,
                progress=0.0, manoeuvre=Manoeuvre.ISO3888_1, plant_mode=PlantMode.RUNNING, flags=0)
    base.update(kw)
    return p.PlantState(**base)


@pytest.mark.parametrize("data, needle", [
    (b"", "PlantState"),
    (b"\xc1", "PlantState"),                       # a byte msgpack never uses
    (msgspec.msgpack.encode([1, 2, 3]), "PlantState"),  # too short
    (msgspec.msgpack.encode({"timestamp_ns": 1}), "PlantState"),  # a map, not the array form
])
def test_malformed_bytes_are_rejected(data, needle):
    with pytest.raises(p.PayloadError, match=needle):
        T.PLANT_STATE.decode(data)


def test_wrong_types_and_enum_values_are_rejected_with_the_field():
    good = msgspec.msgpack.decode(p.encode(_plant()))
    for idx, bad_value, field_hint in ((3, "zero", r"\$\[3\]"), (12, [0.0, 0.0], r"\$\[12\]"),
                                       (23, 99, r"\$\[23\]"), (24, 42, r"\$\[24\]")):
        arr = list(good)
        arr[idx] = bad_value
        with pytest.raises(p.PayloadError, match=field_hint):
            T.PLANT_STATE.decode(msgspec.msgpack.encode(arr))
    with pytest.raises(p.PayloadError, match="hil/plant/state"):
        T.PLANT_STATE.decode(msgspec.msgpack.encode([*good, "extra"]))


def test_state_payload_is_compact():
    assert len(p.encode(_plant())) < 400


def test_docs_list_every_topic_and_struct():
    doc = (ROOT / "docs" / "telemetry.md").read_text()
    for t in T.TOPICS:
        assert f"`{t.key}`" in doc, t.key
    for s in STRUCTS:
        assert s.__name__ in doc, s.__name__
    for f in msgspec.structs.fields(p.PlantState):
        assert f"`{f.name}`" in doc, f.name
