"""The Status tab's CAN view: each service's node (error-active, warning, error-passive, bus-off, with TEC and REC)
from its Health's can_* fields, flagged in the banner when it is not error-active; the bus load measured by the
broker of a timed local bus, checked against frame lengths from can-utils' exact counts (tests/test_canframe.py's
table) and arithmetic done here; and the services' worst-case figure where no timed broker answers. No browser:
the panel's HTML is read as the page would get it."""

from __future__ import annotations

import time
from types import SimpleNamespace

import can
import pytest

from dashboard.app import read_bus_load
from dashboard.model import BusLoad, DashboardModel, assess
from dashboard.panels import COLOURS
from dashboard.panels.status import StatusPanel
from hil import localbus
from hil.bus import LocalBrokerProcess
from tests.conftest import scaled
from tests.dashboard.test_status_run_calibration import _health
from tests.test_timed_bus import recv_frames, wait_nodes

S = 1_000_000_000
FRAME_BITS = 125   # 0x123 with 8 zero bytes: can-utils' CFL_EXACT (tests/test_canframe.py, CAN_UTILS_EXACT)


def _panel(model: DashboardModel):
    """StatusPanel's HTML builders on `model`, without a viser server."""
    return SimpleNamespace(model=model, bus_html=lambda now: StatusPanel.bus_html(SimpleNamespace(model=model), now))


@pytest.mark.parametrize(("state", "words", "colour"), [
    ("active", "error-active", "inherit"),
    ("warning", "error-active, at the warning limit", COLOURS["warn"]),
    ("passive", "error-passive", COLOURS["warn"]),
    ("bus_off", "bus-off", COLOURS["error"]),
])
def test_each_services_can_node_state_with_its_counters(state, words, colour):
    h = _health(can_state=state, can_tec=137, can_rec=5)
    html = StatusPanel.can_html(h)
    assert f'data-can-state="{state}"' in html and 'data-tec="137"' in html and 'data-rec="5"' in html
    assert f"CAN node: {words} · TEC 137 · REC 5" in html and f"color:{colour}" in html


def test_a_bus_without_node_state_says_so_and_the_banner_flags_passive_and_bus_off():
    assert "not reported by its bus" in StatusPanel.can_html(_health())   # socketcan, the hub: "" and -1
    m = DashboardModel()
    m.ingest_health(_health(service="plant", can_state="bus_off", can_tec=256, can_rec=0), 0)
    m.ingest_health(_health(service="controller", can_state="passive", can_tec=3, can_rec=130), 0)
    found = {f.what: f.level for f in assess(m, 1 * S)}
    assert found["plant: CAN node bus-off (TEC 256, REC 0)"] == "error"
    assert found["controller: CAN node error-passive (TEC 3, REC 130)"] == "warn"
    m.ingest_health(_health(service="plant", can_state="active", can_tec=0, can_rec=0), 1 * S)
    assert not any("plant: CAN node" in f.what for f in assess(m, 1 * S))
    # The error frames and refused frames the services count are on the Status tab's counters too.
    m.ingest_health(_health(service="plant", can_state="active", can_error_frames=7, can_enobufs=2), 2 * S)
    found = {f.what for f in assess(m, 2 * S)}
    assert "plant: 7 CAN error frames in the last 10 s" in found
    assert "plant: 2 CAN frames refused (ENOBUFS) in the last 10 s" in found


def test_the_bus_load_is_the_brokers_measurement_of_a_timed_bus(tmp_path):
    path = str(tmp_path / "bus.sock")
    broker = LocalBrokerProcess(path, timeout_s=scaled(20), bitrate_bps=500_000)
    opened = []
    try:
        a = localbus.LocalBus(path, node_name="a")
        b = localbus.LocalBus(path, node_name="b")
        opened += [a, b]
        wait_nodes(path, lambda n: {"a", "b"} <= set(n))
        frames = 40
        for _ in range(frames // 4):
            a.send_burst([can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)] * 4)
            recv_frames(b, 4)
        # A window longer than the bus has lived: every bit the bus carried is in it.
        load = read_bus_load(path, window_s=60.0)
    finally:
        for bus in opened:
            bus.shutdown()
        broker.close()
    assert load is not None and load.bitrate_bps == 500_000 and load.error_frames == 0
    assert load.window_bits == frames * FRAME_BITS
    assert load.load_pct == pytest.approx(100.0 * frames * FRAME_BITS / (500_000 * load.window_ns / 1e9))
    m = DashboardModel()
    m.ingest_bus(load)
    html = _panel(m).bus_html(load.receive_ns)
    assert 'data-source="broker"' in html and f'data-load-pct="{load.load_pct:.3f}"' in html
    assert f"{frames * FRAME_BITS} bits at 500 kbit/s, measured by the broker" in html
    assert read_bus_load(path, window_s=1.0) is None   # the broker is gone


def test_without_a_timed_broker_the_load_is_the_services_worst_case(tmp_path):
    path = str(tmp_path / "instant.sock")
    broker = LocalBrokerProcess(path, timeout_s=scaled(20), bitrate_bps=0)
    try:
        assert read_bus_load(path, window_s=1.0) is None   # instant: no wire, nothing measured
    finally:
        broker.close()
    m = DashboardModel()
    now = time.monotonic_ns()
    assert 'data-source="none"' in _panel(m).bus_html(now)
    m.ingest_health(_health(service="plant", bus_load_pct=29.7), now)
    m.ingest_health(_health(service="controller", bus_load_pct=31.5), now)
    html = _panel(m).bus_html(now)
    assert 'data-source="health"' in html and 'data-load-pct="31.500"' in html and "controller's frame count" in html
    # A stale measurement (the broker stopped answering) gives way to the services' figure.
    m.ingest_bus(BusLoad("x", 12.0, 12.0, S, 60_000, 500_000, 0, now - 10 * S))
    assert 'data-source="health"' in _panel(m).bus_html(now)
