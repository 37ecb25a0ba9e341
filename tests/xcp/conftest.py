import pytest

from tests.xcp.xcplib import ControllerProcess, LocalBroker, SteppedPlant, write_pyxcp_config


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
