"""pyxcp against the controller in real time (no lockstep), beside a real-time plant.

The controller (``python -m controller_svc`` without ``--lockstep``: its own deadline timer, the plant's 10 ms
pace) and the plant (``python -m plant_svc``, real time) run as processes on a private local bus; a third node
records every frame in bus order. A pyxcp 0.29 master connects while both run, reads the EPK, downloads a
parameter and reads it back; the new value's commit shows as CTRL_STATUS.ParamVersion + 1 in the first
controller cycle after the DOWNLOAD's positive response, and every later one. Nothing asserts a wall-clock
bound: the test waits for states of the bus (the controller's READY, its first CTRL_STATUS, the new version),
and a guard only turns a hang into a failure.
"""

import json
import os
import signal
import struct

import pytest

from controller_svc.params.store import parameter_specs
from controller_svc.xcp.core.memory import MemoryMap
from tests.xcp.xcplib import XCP_CMD, XCP_RES, pyxcp_master, write_pyxcp_config

pytestmark = pytest.mark.slow

F32 = struct.Struct("<f")
MEMORY = MemoryMap(parameter_specs())
PARAM = "vehicle.mass_kg"
NEW_MASS = 1850.0
DOWNLOAD, POSITIVE = 0xF0, 0xFF


def test_pyxcp_calibrates_the_real_time_controller_beside_the_real_time_plant(realtime_pair, broker, tmp_path):
    controller, listener, plant = realtime_pair
    # running: the controller answers the plant's cycles on its own
    listener.wait_for(lambda b: len(b.statuses) >= 20, "20 CTRL_STATUS of the running pair")
    address = MEMORY.cal_by_name[PARAM].address
    config = write_pyxcp_config(tmp_path / "pyxcp_conf.py", broker.channel, timeout_s=5.0)
    with pyxcp_master(config) as x:
        conn = x.connect()
        assert conn.commModeBasic.byteOrder == "INTEL" and conn.maxCto == 8
        x.getCommModeInfo()
        assert x.identifier(5) == MEMORY.epk
        x.setMta(address)
        assert F32.unpack(x.upload(4))[0] == 1830.0
        v0 = int(listener.snapshot()[1][-1][1]["ParamVersion"])
        x.push(address, 0, F32.pack(NEW_MASS))
        x.setMta(address)
        assert F32.unpack(x.upload(4))[0] == NEW_MASS, "read back"
        # the commit is on the bus: wait for it (by state), then check where it is
        listener.wait_for(lambda b: any(int(v["ParamVersion"]) == v0 + 1 for _, v in b.statuses),
                          f"CTRL_STATUS.ParamVersion {v0 + 1}")
        x.setMta(address)
        assert F32.unpack(x.upload(4))[0] == NEW_MASS, "read back after the commit"
        x.disconnect()
    # a few more cycles after the session, then stop the plant, then the controller (its own log)
    n = len(listener.snapshot()[1])
    listener.wait_for(lambda b: len(b.statuses) >= n + 10, "10 more CTRL_STATUS after the session")
    assert plant.poll() is None, "the plant was still running its manoeuvre"
    os.kill(plant.pid, signal.SIGTERM)
    out, err = plant.communicate(timeout=60)
    assert plant.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["lockstep"] is False
    log = controller.stop()

    frames, statuses = listener.snapshot()
    cmd_at = next(i for i, (fid, d) in enumerate(frames) if fid == XCP_CMD and d[0] == DOWNLOAD)
    res_at = next(i for i, (fid, d) in enumerate(frames) if i > cmd_at and fid == XCP_RES)
    assert frames[res_at][1][0] == POSITIVE
    before = [int(v["ParamVersion"]) for i, v in statuses if i < cmd_at]
    after = [(int(v["CycleEcho"]), int(v["ParamVersion"])) for i, v in statuses if i > res_at]
    assert before and set(before) == {v0}, "nothing changed before the DOWNLOAD"
    assert after[0][1] == v0 + 1, f"the first cycle after the DOWNLOAD's answer runs the new value: {after[:3]}"
    assert {v for _, v in after} == {v0 + 1}, "and every later cycle"
    between = [int(v["ParamVersion"]) for i, v in statuses if cmd_at < i < res_at]
    assert set(between) <= {v0}, "no commit before the answer"
    versions = log["param_version"].astype(int).tolist()
    assert versions == sorted(versions) and set(versions) == {v0, v0 + 1}, "one commit, in the controller's log"
    assert summary["stats"]["answered_cycles"] > 0, summary["stats"]   # how many in time depends on the load
    print(f"\nreal time: {len(statuses)} CTRL_STATUS on the bus, {sum(f[0] in (XCP_CMD, XCP_RES) for f in frames)} "
          f"XCP frames; new version in cycle {after[0][0]} (first CTRL_STATUS after the answer); plant "
          f"{summary['stats']['answered_cycles']}/{summary['stats']['cycles']} cycles answered")
