"""The service pair over the loopback hub: lockstep determinism, real time, degraded mode."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from controller_svc.core.config import SupervisorParams
from controller_svc.core.types import FaultFlags
from evaluation.runner import RunConfig, run_in_process
from evaluation.service_pair import run_service_pair
from hil.bus import BusConfig, open_bus
from hil.contract import load_codec
from hil.core.codec import RxMonitor, RxStatus
from hil.core.types import CtrlMode
from tests.conftest import ROOT, assert_identical_runs

pytestmark = pytest.mark.slow


def test_lockstep_service_pair_is_bit_identical_to_in_process_and_to_itself(hub_port):
    port, _ = hub_port
    bus = BusConfig(backend="hub", hub_port=port, autostart_hub=False)
    config = RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="proposed", seed=7)
    pair = run_service_pair(config, bus=bus)
    assert pair.completed and pair.cycles > 500
    assert_identical_runs(pair, run_in_process(config))
    assert_identical_runs(pair, run_service_pair(config, bus=bus))
    # Under feedback control the seed (the sensors' noise) must change the run, so equal runs above are the
    # pair's determinism, not a seed that never reached the plant.
    other = run_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="proposed", seed=8))
    assert not np.array_equal(pair.log["y_m"], other.log["y_m"])


def test_plant_lockstep_against_passthrough_controller_is_seed_independent_and_passes(hub_port):
    port, _ = hub_port
    bus = BusConfig(backend="hub", hub_port=port, autostart_hub=False)
    first, other_seed = (run_service_pair(RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="passive", seed=s),
                                          bus=bus) for s in (11, 12))
    assert first.passed  # the driver completes ISO 3888-1 at 60 km/h without control, over the bus
    # Pass-through control reads no noisy sensor (only the driver's requests), so the seed changes nothing.
    assert_identical_runs(first, other_seed)


def spawn(module, args, port):
    return subprocess.Popen([sys.executable, "-m", module, *args, "--bus", "hub", "--hub-port", str(port),
                             "--no-autostart-hub"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)




class Listener(threading.Thread):
    """A third node on the bus that records every frame in arrival order."""

    def __init__(self, port):
        super().__init__(daemon=True)
        self.handle = open_bus(BusConfig(backend="hub", hub_port=port, autostart_hub=False))
        self.frames = []
        self.stop = threading.Event()

    def run(self):
        while not self.stop.is_set():
            msg = self.handle.bus.recv(0.1)
            if msg is not None:
                self.frames.append((msg.arbitration_id, bytes(msg.data)))

    def close(self):
        self.stop.set()
        self.join(5)
        self.handle.close()


def test_real_time_plant_with_passthrough_controller_completes(hub_port, procs):
    port, _ = hub_port
    # The idle timeout runs from READY: on a busy machine the plant's start-up alone took over 5 s, and the
    # controller left before its first frame (0 answered). It only ends the controller; the fixture stops it anyway.
    controller = spawn("controller_svc", ["--strategy", "passive", "--idle-timeout", "60"], port)
    procs.append(controller)
    assert controller.stdout.readline().strip() == "READY"
    plant = spawn("plant_svc", ["--manoeuvre", "hdlc", "--speed", "60"], port)
    procs.append(plant)
    out, err = plant.communicate(timeout=120)
    assert plant.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    stats = summary["stats"]
    assert summary["completed"] and not summary["lockstep"]
    # Answered: the echo came back within the plant's own 10 ms cycle. A passthrough controller answers at once, so
    # a miss is the scheduler's: beside the other worker's real-time stacks, the QEMU guest and a CPU hog, CI runs
    # left 652, 519 and 261 of 740 answered, the last with the plant itself late in 504 cycles (its own deadline
    # passed before it woke, so no answer could count). This checks function: answers come, and at least half of
    # the cycles the plant kept in time are answered (a controller that never answered in real time answers none);
    # the timing itself is the latency suite's and the bench's to grade.
    on_time = stats["cycles"] - stats["late_cycles"]
    assert stats["answered_cycles"] > 0 and stats["answered_cycles"] >= 0.5 * on_time, json.dumps(stats)
    assert summary["passed"], summary


def test_killing_the_sensor_stream_degrades_within_three_cycles_and_recovers_within_ten(hub_port, procs):
    port, _ = hub_port
    listener = Listener(port)
    listener.start()
    try:
        controller = spawn("controller_svc", ["--strategy", "proposed", "--idle-timeout", "60"], port)
        procs.append(controller)
        assert controller.stdout.readline().strip() == "READY"
        plant = spawn("plant_svc", ["--manoeuvre", "hdlc", "--speed", "50", "--mute", "150:40",
                                    "--cycles", "300"], port)
        procs.append(plant)
        plant.communicate(timeout=120)
        time.sleep(0.2)
    finally:
        listener.close()
    codec = load_codec()
    events = []  # ("plant", cycle) or ("ctrl", echo, mode) in bus order
    for frame_id, data in listener.frames:
        # A fresh monitor per frame checks CRC and ranges; the alive counter legitimately jumps over the gap.
        result = RxMonitor(codec, ["PLANT_STATUS", "CTRL_STATUS"]).feed(frame_id, data, 0)
        if result.status is not RxStatus.OK:
            continue
        if result.name == "PLANT_STATUS":
            events.append(("plant", int(result.values["CycleCounter"])))
        elif result.name == "CTRL_STATUS":
            events.append(("ctrl", int(result.values["CycleEcho"]), CtrlMode(int(result.values["CtrlMode"])),
                           FaultFlags(int(result.values["FaultFlags"]))))
    plant_cycles = [e[1] for e in events if e[0] == "plant"]
    assert 149 in plant_cycles and 190 in plant_cycles and not set(range(150, 190)) & set(plant_cycles)
    last_before = next(i for i, e in enumerate(events) if e == ("plant", 149))
    # An answer to an earlier cycle that a VM stall delayed past PLANT_STATUS 149 is not after the gap.
    after_gap = [e for e in events[last_before + 1:] if e[0] == "ctrl" and e[1] >= 149]
    assert after_gap[0][1] == 149  # the answer to cycle 149 itself (NORMAL unless a VM stall before it
    #                                already tripped the deadline timer: that is the same mechanism)
    # The stream stopped: the controller answers on its deadline timer, flagged INPUT_TIMEOUT; it bridges two
    # cycles on the last valid inputs (NORMAL, INPUTS_HELD) and is DEGRADED by the third (CONTROL.md).
    assert all(e[3] & FaultFlags.INPUT_TIMEOUT for e in after_gap[1:4]), after_gap[:5]
    assert any(e[2] is CtrlMode.DEGRADED for e in after_gap[1:4]), after_gap[:5]
    assert all(e[3] & FaultFlags.INPUTS_HELD for e in after_gap[1:4] if e[2] is CtrlMode.NORMAL), after_gap[:5]
    resume = next(i for i, e in enumerate(events) if e == ("plant", 190))
    answers = [e for e in events[resume:] if e[0] == "ctrl" and e[1] >= 190]
    first_normal = next(e[1] for e in answers if e[2] is CtrlMode.NORMAL)
    assert first_normal - 190 < 10, answers[:12]
    if not any(e[3] & FaultFlags.INPUT_TIMEOUT for e in answers if e[1] < first_normal):
        # No stall after the stream returned: the inputs resynchronised after their timeout, so NORMAL
        # comes exactly on the n-th valid cycle.
        assert first_normal - 190 == SupervisorParams().recovery_cycles - 1, answers[:12]
    degraded_after = next(i for i, e in enumerate(after_gap[1:], 1) if e[2] is CtrlMode.DEGRADED)
    print(f"degraded at controller answer {degraded_after} after the stream stopped; "
          f"normal again {first_normal - 190 + 1} plant cycles after it resumed")


def test_proposed_completes_iso3888_1_at_90_over_the_bus_and_tracks_better_than_passive(hub_port):
    """The closed-loop acceptance: lockstep over the hub, ISO 3888-1, 90 km/h, mu 0.85."""
    port, _ = hub_port
    bus = BusConfig(backend="hub", hub_port=port, autostart_hub=False)
    runs = {s: run_service_pair(RunConfig(manoeuvre="hdlc", speed_kmh=90, mu=0.85, strategy=s, seed=0), bus=bus)
            for s in ("proposed", "passive")}
    proposed, passive = runs["proposed"], runs["passive"]
    assert proposed.passed, (proposed.cone_strikes, proposed.spun, proposed.extra)
    assert proposed.completed and proposed.cone_strikes == 0 and not proposed.spun

    def max_yaw_error(r):
        return float(np.max(np.abs(r.log["yaw_rate_radps"] - r.controller["omega_r_ref_radps"])))

    # Both against a driver reference: proposed's own, and the bicycle-model intention passive reports.
    assert max_yaw_error(proposed) < max_yaw_error(passive)
    assert max_yaw_error(proposed) < np.radians(10.0)
