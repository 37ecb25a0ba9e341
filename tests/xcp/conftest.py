import subprocess
import sys

import pytest

from tests.conftest import ROOT
from tests.xcp.xcplib import BusListener, ControllerProcess, LocalBroker, SteppedPlant, write_pyxcp_config


class XcpRig:
    def __init__(self, broker, controller, plant, config_file):
        self.broker, self.controller, self.plant, self.config_file = broker, controller, plant, config_file


@pytest.fixture
def broker(tmp_path):
    """A private local-bus broker, stopped by its PID."""
    b = LocalBroker(tmp_path)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture
def xcp_rig(tmp_path, broker):
    """A private local bus, the controller process (lockstep, XCP on by default) and the stepped plant.
    Everything started here is stopped by its PID in the finalizer, even when the test fails."""
    controller = plant = None
    try:
        controller = ControllerProcess(broker.channel, tmp_path / "ctrl")
        plant = SteppedPlant(broker.channel, diagnose=controller.describe)
        yield XcpRig(broker, controller, plant, write_pyxcp_config(tmp_path / "pyxcp_conf.py", broker.channel))
    finally:
        if plant is not None:
            plant.close()
        if controller is not None:
            controller.kill()


@pytest.fixture
def realtime_pair(tmp_path, broker):
    """Controller (real time, READY handshake), a listener, then the real-time plant (hdlc at 15 km/h: about
    40 s of course, far more than the session needs; it is stopped with SIGTERM once the test is done).
    Everything is stopped by its PID in the finalizer."""
    controller = listener = plant = None
    try:
        controller = ControllerProcess(broker.channel, tmp_path / "ctrl", "--idle-timeout", "30", lockstep=False)
        listener = BusListener(broker.channel)
        plant = subprocess.Popen([sys.executable, "-m", "plant_svc", "--manoeuvre", "hdlc", "--speed", "15",
                                  "--bus", "local", "--channel", broker.channel, "--no-autostart-hub"],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        yield controller, listener, plant
    finally:
        if plant is not None and plant.poll() is None:
            plant.kill()
            plant.wait(10)
        if listener is not None:
            listener.close()
        if controller is not None:
            controller.kill()
