"""Two processes, plant and controller, exchange the full message set over the loopback hub."""

import json
import subprocess
import sys
import time

import psutil

from hil.contract import load_codec
from tests.conftest import ROOT
from tests.netcheck import listening_addresses, non_loopback

CYCLES = 1000


def spawn(role, port, cycles=CYCLES, extra=()):
    return subprocess.Popen([sys.executable, "-m", "hil.exchange", "--role", role, "--bus", "hub",
                             "--hub-port", str(port), "--no-autostart-hub", "--cycles", str(cycles), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)




def report(proc, timeout):
    out, err = proc.communicate(timeout=timeout)
    assert out.strip(), f"no report; stderr: {err[-2000:]}"
    return json.loads(out.strip().splitlines()[-1])


def test_two_processes_exchange_1000_cycles_over_the_hub(hub_port, procs):
    port, hub = hub_port
    controller = spawn("controller", port)
    procs.append(controller)
    assert controller.stdout.readline().strip() == "READY"
    plant = spawn("plant", port)
    procs.append(plant)

    # While they run: nothing of the stack listens beyond loopback.
    time.sleep(1.0)
    pids = [hub.pid, controller.pid, plant.pid]
    assert all(psutil.pid_exists(p) for p in pids)
    addresses = listening_addresses(pids)
    assert any(pid == hub.pid for pid, _, _ in addresses), "the hub should be listening"
    assert non_loopback(addresses) == []

    plant_report = report(plant, timeout=120)
    controller_report = report(controller, timeout=30)
    codec = load_codec()
    n_plant, n_ctrl = len(codec.sent_by("PLANT")), len(codec.sent_by("CONTROLLER"))
    assert (n_plant, n_ctrl) == (7, 4)
    for r in (plant_report, controller_report):
        assert r["backend"] == "hub"
        assert r["errors"] == []
        assert r["cycles_checked"] == CYCLES and r["cycles_sent"] == CYCLES
        assert r["incomplete_cycles"] == 0 and r["misordered"] == 0 and r["value_mismatches"] == 0
        assert not any(r["e2e_errors"].values()), r["e2e_errors"]
        assert r["all_valid"] and r["clean"]
    assert controller_report["frames_received"] == CYCLES * n_plant
    assert plant_report["frames_received"] == CYCLES * n_ctrl
    assert plant_report["frames_sent"] == CYCLES * n_plant
    assert plant_report["rtt_p50_ms"] is not None


def test_lockstep_exchange(hub_port, procs):
    port, _ = hub_port
    controller = spawn("controller", port, cycles=200)
    procs.append(controller)
    assert controller.stdout.readline().strip() == "READY"
    plant = spawn("plant", port, cycles=200, extra=["--lockstep"])
    procs.append(plant)
    r = report(plant, timeout=60)
    assert r["clean"] and r["cycles_checked"] == 200
    assert report(controller, timeout=30)["clean"]


def test_controller_reports_missing_plant(hub_port, procs):
    port, _ = hub_port
    controller = spawn("controller", port, cycles=10, extra=["--idle-timeout", "1"])
    procs.append(controller)
    r = report(controller, timeout=30)
    assert controller.returncode == 1
    assert not r["clean"] and r["cycles_checked"] == 0 and "no frame" in r["errors"][0]
