"""pyxcp's own tools and a data-set download against the controller process (lockstep, on a private local bus).

* ``xcp-info`` (pyxcp's exploration scan: IDs, protection, DAQ, PAG with every segment and page, GET_SLAVE_ID)
  runs to its end without an unhandled error;
* ``xcp-fetch-a2l`` (GET_ID type 4, then UPLOAD) writes exactly the text ``hil a2l`` writes (the one
  test_a2l checks with a2ltool's strict mode);
* a data set of every parameter, written between USER_CMD begin and end in three orders (one through a state
  the cross-field rules refuse), applies whole in one parameter version, as CTRL_STATUS shows; an invalid set
  applies nothing.
"""

from __future__ import annotations

import random
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from controller_svc.calfiles import a2l_for_controller
from controller_svc.params.store import ParameterStore, parameter_specs
from controller_svc.xcp.core.memory import MemoryMap
from controller_svc.xcp.core.protocol import UserCmd
from tests.xcp.xcplib import pyxcp_master

pytestmark = pytest.mark.slow

MEMORY = MemoryMap(parameter_specs())
BIN = Path(sys.executable).parent
START = "steering_ratio.transition_start_speed_mps"
END = "steering_ratio.transition_end_speed_mps"


def _tool(name: str, config: Path, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / name), "-c", str(config)], cwd=cwd, capture_output=True, text=True,
                          timeout=600, stdin=subprocess.DEVNULL)


def test_xcp_info_scans_the_controller_without_an_unhandled_error(xcp_rig, tmp_path):
    run = _tool("xcp-info", xcp_rig.config_file, tmp_path)
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-3000:]
    assert "Traceback" not in out and "Done." in run.stdout, out[-3000:]
    assert MEMORY.epk in run.stdout, "the ID scan shows the EPK"
    assert "'maxPages': 2" in run.stdout, "PAG: the calibration segment with its two pages"
    assert "CAN identifier for CMD/STIM" in run.stdout, "GET_SLAVE_ID answered"
    assert xcp_rig.controller.alive(), xcp_rig.controller.describe()


def test_xcp_fetch_a2l_gets_the_a2l_that_hil_a2l_writes(xcp_rig, tmp_path):
    run = _tool("xcp-fetch-a2l", xcp_rig.config_file, tmp_path)
    assert run.returncode == 0, (run.stdout + run.stderr)[-3000:]
    fetched = (tmp_path / "hil4ws_controller.a2l").read_text()
    assert fetched == a2l_for_controller()


def _f32(value: float) -> bytes:
    return struct.pack("<f", value)


def _write_set(x, values: dict[str, float | int]) -> None:
    x.userCmd(UserCmd.BEGIN_DATA_SET, b"")
    for name, value in values.items():
        entry = MEMORY.cal_by_name[name]
        x.setMta(entry.address)
        x.download(_f32(value) if entry.type == "f32" else struct.pack("<i", int(value)))
    x.userCmd(UserCmd.END_DATA_SET, b"")


def _new_set() -> dict[str, float | int]:
    """Every parameter changed (by a step inside its range), the transition zone moved up so that writing
    its start first passes through start > end."""
    values = ParameterStore().values()
    out = {}
    for spec in parameter_specs():
        v = values[spec.name]
        step = spec.step or 1
        new = v + step if v + step <= spec.max else v - step
        out[spec.name] = int(new) if spec.type == "int" else float(struct.unpack("<f", _f32(new))[0])
    out[START], out[END] = values[END] + 2.0, values[END] + 6.0
    return out


def test_a_data_set_of_every_parameter_applies_whole_in_one_version_in_any_order(xcp_rig):
    from pyxcp.master.errorhandler import SystemExit as PyxcpSystemExit

    plant = xcp_rig.plant
    names = [s.name for s in parameter_specs()]
    base = ParameterStore().values()
    target = _new_set()
    assert target[START] > base[END], "the first order below passes through start > end"
    orders = [[START, *[n for n in names if n != START]], list(reversed(names)),
              random.Random(7).sample(names, len(names))]
    with pyxcp_master(xcp_rig.config_file) as x:
        x.connect()
        for k, order in enumerate(orders):
            values = target if k % 2 == 0 else base     # there and back: every parameter changes each time
            v0 = plant.step()[-1].param_version
            _write_set(x, {n: values[n] for n in order})
            versions = [a.param_version for a in plant.step(3)]
            assert versions == [v0 + 1] * 3, f"order {k}: one version for the whole set: {versions}"
            for name in names:
                entry = MEMORY.cal_by_name[name]
                x.setMta(entry.address)
                assert x.upload(4) == MEMORY.slot_bytes(entry, values[name]), (k, name)
        v0 = plant.step()[-1].param_version
        bad = {"vehicle.mass_kg": 1700.0, END: base[START] - 1.0}    # the last set moved start up: end < start
        with pytest.raises(PyxcpSystemExit):
            _write_set(x, bad)                           # END refuses the set: end below start
        assert [a.param_version for a in plant.step(3)] == [v0] * 3, "nothing of an invalid set applies"
        x.setMta(MEMORY.cal_by_name["vehicle.mass_kg"].address)
        assert x.upload(4) == MEMORY.slot_bytes(MEMORY.cal_by_name["vehicle.mass_kg"], target["vehicle.mass_kg"]), \
            "the last set's value stays"
        x.disconnect()
