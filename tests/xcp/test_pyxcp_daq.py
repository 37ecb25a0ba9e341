"""Dynamic DAQ with pyxcp's own DAQ processor against the controller process: 2 s of 15 signals, every sample
equal to what the controller logged for the same cycle; a configuration beyond the bus budget is refused."""

import numpy as np
import pytest
from pyxcp.daq_stim import DaqList, DaqOnlinePolicy
from pyxcp.master.errorhandler import SystemExit as PyxcpSystemExit

from controller_svc.params.store import parameter_specs
from controller_svc.xcp.core.memory import MemoryMap
from tests.xcp.xcplib import pyxcp_application, pyxcp_master

pytestmark = pytest.mark.slow

MEMORY = MemoryMap(parameter_specs())
BY_NAME = {e.name: e for e in MEMORY.meas}
PYXCP_TYPE = {"f32": "F32", "u32": "U32", "i32": "I32"}
# DAQ signal -> column of the controller's own per-cycle log (controller_log.npz). pyxcp 0.29 puts one 4-byte
# signal per DTO (two do not fit its 7-byte entry limit) plus an ODT for the timestamp: 12 signals are 13 frames
# of at most 5 bytes per cycle, 27.3 % of 500 kbit/s, with the contract's 29.7 % within the 60 % budget.
LOGGED = {
    "references.omega_r_ref_radps": "omega_r_ref_radps", "references.beta_ref_rad": "beta_ref_rad",
    "references.omega_rd_radps": "omega_rd_radps", "coordination.eta_4wd": "eta_4wd",
    "coordination.eta_fws": "eta_fws", "coordination.eta_rws": "eta_rws", "feedforward.eta1": "eta1",
    "feedforward.eta2": "eta2", "smc.sliding_s": "sliding_s", "smc.delta_mz_nm": "delta_mz_nm",
    "status.mode": "mode", "status.cycle": "cycle",
}


class Collect(DaqOnlinePolicy):
    """What a user's on-line DAQ policy does: keep every decoded sample."""

    def __init__(self, daq_lists):
        super().__init__(daq_lists)
        self.rows: list[tuple[int, int, int, list]] = []

    def initialize(self):
        pass

    def finalize(self):
        pass

    def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
        self.rows.append((daq_list, timestamp0, timestamp1, list(payload)))


def daq_list(names, prescaler=1):
    return DaqList(name="controller", event_num=0, stim=False, enable_timestamps=True,
                   measurements=[(n, BY_NAME[n].address, 0, PYXCP_TYPE[BY_NAME[n].type]) for n in names],
                   priority=0, prescaler=prescaler)


def test_two_seconds_of_daq_match_the_controller_log_cycle_by_cycle(xcp_rig):
    plant = xcp_rig.plant
    plant.step(100)
    app = pyxcp_application(xcp_rig.config_file)
    policy = Collect([daq_list(list(LOGGED))])
    with pyxcp_master(app, policy=policy) as x:
        x.connect()
        x.getCommModeInfo()
        policy.setup()
        names = [h[0] for h in policy.daq_lists[0].headers]   # pyxcp's payload order (by address)
        assert sorted(names) == sorted(LOGGED)
        at_cycle = names.index("status.cycle")
        policy.start()
        first = plant.node.cycle
        plant.step(200)                                    # 2 s of controller time
        last = plant.node.cycle - 1
        # the DTOs of the last cycles may still be in flight: step on until they are in (no sleeps)
        for _ in range(50):
            if policy.rows and int(policy.rows[-1][3][at_cycle]) >= last:
                break
            plant.step(1)
        policy.stop()
        clock = x.getDaqClock()
        x.disconnect()
    log = xcp_rig.controller.stop()
    by_cycle = {int(c): i for i, c in enumerate(log["cycle"])}
    samples = {int(r[3][at_cycle]): r for r in policy.rows}
    assert set(range(first, last + 1)) <= set(samples), "no cycle of the 2 s is missing"
    assert len(samples) == len(policy.rows), "no cycle sampled twice"
    start = min(samples)
    for cycle in range(first, last + 1):
        _, _, ts_ns, values = samples[cycle]
        # pyxcp reports the slave's timestamps relative to the first sample, in ns
        assert ts_ns == (cycle - start) * 10_000_000, "the DAQ timestamp is the controller's time of that cycle"
        row = by_cycle[cycle]
        for name, value in zip(names, values, strict=True):
            want = log[LOGGED[name]][row]
            if BY_NAME[name].type == "f32":
                assert value == np.float32(want) or (np.isnan(value) and np.isnan(want)), (cycle, name)
            else:
                assert value == int(want), (cycle, name)
    varying = [n for n in names if len({samples[c][3][names.index(n)] for c in range(first, last + 1)}) > 1]
    assert len(varying) >= 8, f"the comparison is not vacuous: {varying}"
    assert clock.timestamp * 10_000 >= last * 10_000_000, "GET_DAQ_CLOCK runs on the same time base"


def test_a_daq_configuration_beyond_the_bus_budget_is_refused(xcp_rig):
    plant = xcp_rig.plant
    plant.step(5)
    everything = [e.name for e in MEMORY.meas]           # 52 signals: 53 DTOs per cycle, far over 60 %
    app = pyxcp_application(xcp_rig.config_file)
    with pyxcp_master(app, policy=Collect([daq_list(everything)])) as x:
        x.connect()
        x.getCommModeInfo()
        with pytest.raises(PyxcpSystemExit) as info:
            x.transport.policy.setup()
        assert str(info.value.error_code) == "ERR_DAQ_CONFIG"
        assert not x.getStatus().sessionStatus.daqRunning
        x.disconnect()
    slow = Collect([daq_list(everything, prescaler=4)])   # a quarter of the rate fits
    with pyxcp_master(app, policy=slow) as x:
        x.connect()
        x.getCommModeInfo()
        slow.setup()
        slow.start()
        plant.step(40)
        for _ in range(20):
            if len(slow.rows) >= 10:
                break
            plant.step(1)
        slow.stop()
        x.disconnect()
    assert 10 <= len(slow.rows) <= 16
