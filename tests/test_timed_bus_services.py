"""The plant and controller services on a timed local bus that corrupts the plant's first frames and then is held
by a babbling node at the top priority: both count every frame their transmit queue refused (ENOBUFS) and every
error frame, decode no error frame as a message, keep running through it and answer again after it, and put their
node's state into their Health fields."""

from __future__ import annotations

import threading
import time

from controller_svc.core.controller import Controller
from controller_svc.node import ControllerNode
from controller_svc.params.store import ParameterStore
from controller_svc.service import ControllerService
from hil import busctl, localbus
from hil.bus import LocalBrokerProcess
from hil.contract import load_codec
from hil.telemetry import payloads as p
from hil.telemetry.health import can_node_fields
from plant_svc.core.manoeuvres import get_scenario
from plant_svc.core.plant import Plant
from plant_svc.node import PlantNode
from plant_svc.service import PlantService
from tests.conftest import scaled

PLANT_BURST, CONTROLLER_BURST = 7, 4
CORRUPTED = 3
BABBLE_MS = 200


def _plant() -> PlantNode:
    plant = PlantNode(Plant(scenario=get_scenario("hdlc"), seed=1), load_codec())
    plant.start(scenario=get_scenario("hdlc"), entry_speed_mps=20.0, noise=False)
    return plant


def _controller(bus) -> ControllerService:
    store = ParameterStore()
    return ControllerService(bus, ControllerNode(Controller(store.snapshot(), "proposed"), load_codec(), store))


def test_the_services_count_what_the_bus_refused_and_decode_no_error_frame(tmp_path):
    path = str(tmp_path / "bus.sock")
    broker = LocalBrokerProcess(path, timeout_s=scaled(20), bitrate_bps=500_000)
    buses = []
    try:
        pbus, cbus = localbus.LocalBus(path, node_name="plant"), localbus.LocalBus(path, node_name="controller")
        buses += [pbus, cbus]
        busctl.fault(path, "corrupt", sender="plant", count=CORRUPTED)
        plant, controller = _plant(), _controller(cbus)
        cycles: list[tuple[int, int, int]] = []   # (time, cycle, the controller's last echo) per plant cycle
        service = PlantService(pbus, plant, on_cycle=lambda n: cycles.append((time.monotonic_ns(), n.cycle,
                                                                             n.last_echo)))
        stop = threading.Event()
        threads = [threading.Thread(target=controller.run, kwargs={"stop": stop}, daemon=True),
                   threading.Thread(target=service.run, kwargs={"max_cycles": 80}, daemon=True)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + scaled(20)
        while len(cycles) < 10 and time.monotonic() < deadline:   # the loop runs: then the babbler takes the bus
            time.sleep(0.01)
        babble = busctl.fault(path, "babble", id=0x001, duration_ms=BABBLE_MS)
        threads[1].join(scaled(30))
        stop.set()
        threads[0].join(scaled(10))
        assert not any(t.is_alive() for t in threads)
        babbler = busctl.node(path, babble["node"])
    finally:
        for bus in buses:
            bus.shutdown()
        broker.close()
    stats, ctrl = service.stats, controller.stats
    # Every frame of every burst was either sent or refused and counted, and the babble made both refuse some.
    assert stats.frames_sent + stats.enobufs == PLANT_BURST * (stats.cycles + 1) and stats.enobufs > 0
    assert ctrl.frames_sent + ctrl.enobufs == CONTROLLER_BURST * ctrl.cycles and ctrl.enobufs > 0
    assert ctrl.deadline_cycles > 0   # it bridged the silence ...
    assert any(t > babble["until_ns"] and echo == (cycle - 1) % 65536 for t, cycle, echo in cycles), \
        "... and answered the plant again after the babble"
    # The corrupted transmissions: the plant saw its bit errors, the controller the stuff errors. The only IDs
    # the nodes did not know were the babbler's: no error frame was taken for a message.
    assert stats.error_frames == CORRUPTED and ctrl.error_frames == CORRUPTED
    assert plant.rx.unknown_id == controller.node.rx.unknown_id == babbler["tx_frames"] > 0
    fields = can_node_fields(pbus, stats)
    assert fields == {"can_state": "active", "can_tec": 8 * CORRUPTED, "can_rec": 0, "can_enobufs": stats.enobufs,
                      "can_error_frames": CORRUPTED}
    health = p.Health(timestamp_ns=1, service="plant", window_s=1.0, cycle=0, period_mean_us=0.0,
                      period_jitter_us=0.0, period_max_us=0.0, late_cycles=0, overruns=0, latency_us=0.0,
                      bus_load_pct=0.0, frames_rx_per_s=0.0, frames_tx_per_s=0.0, e2e_errors=0, timeouts=0, **fields)
    decoded = p.decode(p.encode(health), p.Health)   # the fields survive the wire (the NaN defaults aside)
    assert {k: getattr(decoded, k) for k in fields} == fields
    # A bus that keeps no node state (socketcan, the hub) leaves the Health's "" and -1: not measured.
    assert can_node_fields(object(), stats) == {"can_enobufs": stats.enobufs, "can_error_frames": CORRUPTED}
