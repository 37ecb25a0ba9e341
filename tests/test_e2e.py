"""E2E protection is AUTOSAR Profile 1 (data ID mode BOTH): checked against an independent implementation, PyPI
autosar-e2e (`e2e.p01`), frame by frame over a whole lockstep run, and property by property on the CRC."""

import itertools
from collections import defaultdict

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller_svc.node import ControllerNode
from evaluation.runner import RunConfig, make_controller, make_plant, start_plant
from hil.contract import load_codec
from hil.core.codec import RxMonitor, RxStatus
from hil.core.e2e import COUNTER_MODULO, counter_delta, crc8_j1850, e2e_crc
from plant_svc.node import PlantNode

p01 = pytest.importorskip("e2e.p01", reason="autosar-e2e (the independent Profile 1 checker) not installed")


def crc8_bitwise(data: bytes, init: int = 0xFF, xorout: int = 0xFF) -> int:
    """Reference CRC-8 with the SAE J1850 polynomial computed bit by bit, independent of the table-driven code."""
    crc = init
    for byte in data:
        for i in range(7, -1, -1):
            bit = (byte >> i) & 1
            top = (crc >> 7) & 1
            crc = (crc << 1) & 0xFF
            if top ^ bit:
                crc ^= 0x1D
    return crc ^ xorout


def test_crc8_j1850_check_value():
    # The published check value of CRC-8/SAE-J1850 for the ASCII string "123456789".
    assert crc8_j1850(b"123456789") == 0x4B


@given(st.binary(min_size=0, max_size=16))
def test_table_crc_matches_bitwise_reference(data):
    assert crc8_j1850(data) == crc8_bitwise(data)


@given(st.integers(0, 0xFFFF), st.binary(min_size=7, max_size=7))
def test_the_crc_is_profile_1s(data_id, payload):
    frame = bytearray(b"\x00" + payload)
    p01.e2e_p01_protect(frame, data_id, data_id_mode=p01.E2E_P01_DATAID_BOTH, increment_counter=False)
    assert e2e_crc(data_id, payload) == frame[0]
    assert e2e_crc(data_id, payload) == crc8_bitwise(bytes([data_id & 0xFF, data_id >> 8]) + payload, 0x00, 0x00)


def test_the_counter_runs_0_to_14_as_profile_1s():
    frame = bytearray(8)
    seen = []
    for _ in range(32):
        p01.e2e_p01_protect(frame, 0x1100, data_id_mode=p01.E2E_P01_DATAID_BOTH)
        seen.append(frame[1] & 0x0F)
    assert COUNTER_MODULO == 15 and max(seen) == 14
    assert all(counter_delta(a, b) == 1 for a, b in itertools.pairwise(seen))


def test_a_received_counter_of_15_is_refused():
    codec = load_codec()
    rx = RxMonitor(codec, ["VEH_MOTION_1"])
    spec = codec.spec("VEH_MOTION_1")
    _, data = codec.encode("VEH_MOTION_1", {"VehSpeed": 20.0, "LongAccel": 0.0, "LatAccel": 0.0})
    bad = bytearray(data)
    bad[1] = (bad[1] & 0xF0) | 15
    bad[0] = e2e_crc(spec.data_id, bad[1:])
    # The CRC is right (by the bit-wise reference); only the counter is wrong, and Profile 1 refuses it too.
    assert bad[0] == crc8_bitwise(bytes([spec.data_id & 0xFF, spec.data_id >> 8]) + bytes(bad[1:]), 0x00, 0x00)
    assert not p01.e2e_p01_check(bytearray(bad), spec.data_id)
    assert rx.feed(spec.frame_id, bytes(bad), 0).status is RxStatus.COUNTER_JUMP


def test_every_frame_of_a_lockstep_run_passes_the_independent_checker():
    config = RunConfig(manoeuvre="hdlc", speed_kmh=80.0, strategy="proposed", seed=1)
    plant = PlantNode(make_plant(config), load_codec())
    controller, store = make_controller(config)
    ctrl = ControllerNode(controller, load_codec(), store, perf_ns=lambda: 0)
    start_plant(plant, config)
    specs = {s.frame_id: s for s in load_codec().specs.values() if s.protected}
    counters: dict[int, list[int]] = defaultdict(list)
    frames = 0
    while not plant.finished and plant.cycle < 700:
        answer = []
        for frame_id, data in plant.sensor_frames():
            answer = ctrl.on_frame(frame_id, data, 0) or answer
            assert p01.e2e_p01_check(bytearray(data), specs[frame_id].data_id,
                                     data_id_mode=p01.E2E_P01_DATAID_BOTH), (hex(frame_id), data.hex())
            counters[frame_id].append(data[1] & 0x0F)
            frames += 1
        for frame_id, data in answer:
            assert p01.e2e_p01_check(bytearray(data), specs[frame_id].data_id,
                                     data_id_mode=p01.E2E_P01_DATAID_BOTH), (hex(frame_id), data.hex())
            counters[frame_id].append(data[1] & 0x0F)
            frames += 1
            plant.on_frame(frame_id, data, 0)
        plant.advance()
    assert frames > 5000 and len(counters) == 11
    for frame_id, seq in counters.items():  # every ID's counter steps by one and never shows 15
        assert max(seq) == 14 and all((b - a) % 15 == 1 for a, b in itertools.pairwise(seq)), hex(frame_id)
