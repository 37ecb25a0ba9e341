"""With the controller's telemetry on: every applied XCP write lands in the calibration log with source "xcp", a
COPY_CAL_PAGE into the reference page too (page "reference"), SET_REQUEST stores page 0 as a parameter file in
--param-dir, and `hil dcm export|import` work on the running controller (the import applies at a cycle
boundary)."""

import os
import struct
import subprocess
import sys
import threading

import pytest

from controller_svc.calibration import CalibrationClient
from controller_svc.params.store import ParameterStore
from controller_svc.xcp.core.memory import MemoryMap
from hil.telemetry.session import free_base_port, open_session
from hil.telemetry.topics import CALIB_LOG
from tests.conftest import ROOT
from tests.xcp.xcplib import ControllerProcess, SteppedPlant, pyxcp_master, write_pyxcp_config

pytestmark = pytest.mark.slow

MEMORY = MemoryMap(ParameterStore.specs())
LAMBDA = "smc.reaching_gain_lambda_1ps"


class LogWatch:
    def __init__(self):
        self.entries = []
        self.cond = threading.Condition()

    def __call__(self, sample):
        with self.cond:
            self.entries.append(CALIB_LOG.decode(sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, pred, timeout_s=10.0):
        with self.cond:
            assert self.cond.wait_for(lambda: any(pred(e) for e in self.entries), timeout_s), self.entries
            return next(e for e in self.entries if pred(e))


def test_xcp_writes_are_logged_with_source_xcp_and_dcm_reaches_the_running_controller(broker, tmp_path, monkeypatch):
    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(free_base_port()))
    params = tmp_path / "params"
    params.mkdir()
    ctrl = ControllerProcess(broker.channel, tmp_path / "ctrl", "--telemetry", "--param-dir", str(params),
                             env=dict(os.environ))
    plant = session = None
    try:
        plant = SteppedPlant(broker.channel, diagnose=ctrl.describe)
        session = open_session("xcptest")
        watch = LogWatch()
        sub = session.declare_subscriber(CALIB_LOG.key, watch)
        CalibrationClient(session, timeout_s=10).list()        # the link to the controller is up
        plant.step(3)
        with pyxcp_master(write_pyxcp_config(tmp_path / "pyxcp_conf.py", broker.channel)) as x:
            x.connect()
            x.getCommModeInfo()
            x.push(MEMORY.cal_by_name[LAMBDA].address, 0, struct.pack("<f", 12.5))
            answer = plant.step(1)[0]
            entry = watch.wait_for(lambda e: e.parameter == LAMBDA)
            assert (entry.source, entry.old, entry.new, entry.page) == ("xcp", 10.0, 12.5, "working")
            assert entry.version == answer.param_version and entry.cycle == answer.cycle
            x.copyCalPage(0, 0, 0, 1)                          # working -> reference
            ref = watch.wait_for(lambda e: e.parameter == LAMBDA and e.page == "reference")
            assert (ref.source, ref.op, ref.old, ref.new, ref.cycle) == ("xcp", "copy_cal_page", 10.0, 12.5, -1)
            x.setRequest(0x01, 0)                              # store calibration data
            stored = ParameterStore()
            stored.load_json(params / "xcp_stored.json")
            stored.commit()
            assert stored.values()[LAMBDA] == 12.5

            env = dict(os.environ)
            dcm = tmp_path / "live.dcm"
            exp = subprocess.run([sys.executable, "-m", "hil_cli", "dcm", "export", "--out", str(dcm)], cwd=ROOT,
                                 env=env, capture_output=True, text=True, timeout=60)
            assert exp.returncode == 0, exp.stderr
            assert f"FESTWERT {LAMBDA}\n   LANGNAME" in dcm.read_text() and "WERT 12.5\n" in dcm.read_text()
            dcm.write_text(dcm.read_text().replace("WERT 12.5\n", "WERT 14.25\n"))
            imp = subprocess.Popen([sys.executable, "-m", "hil_cli", "dcm", "import", str(dcm)], cwd=ROOT, env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                for _ in range(5000):                        # the import waits for a cycle boundary: give it cycles
                    if imp.poll() is not None:
                        break
                    plant.step(1)
                _out, err = imp.communicate(timeout=60)
            finally:
                if imp.poll() is None:
                    imp.kill()
            assert imp.returncode == 0, err
            entry = watch.wait_for(lambda e: e.parameter == LAMBDA and e.new == 14.25)
            assert entry.source == "dcm"
            x.setMta(MEMORY.cal_by_name[LAMBDA].address)
            assert struct.unpack("<f", x.upload(4))[0] == 14.25
            x.disconnect()
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        if plant is not None:
            plant.close()
        ctrl.kill()
