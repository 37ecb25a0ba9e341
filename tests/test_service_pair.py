"""The persistent service pair (a HIL bench): many lockstep runs on one controller and one plant process,
each identical to its in-process run, and clear refusals of bad orders that leave the pair working."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from evaluation.runner import RunConfig, run_in_process
from evaluation.service_pair import ServiceError, ServicePair
from hil import localbus
from hil.bus import LocalBrokerProcess, open_bus
from hil.contract import load_codec
from tests.conftest import ROOT, assert_identical_runs, scaled

pytestmark = pytest.mark.slow


def test_one_pair_runs_many_configurations_each_identical_to_its_in_process_run():
    configs = [
        RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="proposed", seed=3),
        RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="passive", seed=3),
        RunConfig(manoeuvre="slalom", speed_kmh=50, strategy="mpc", seed=1, mu_est_bias=-0.1),
        RunConfig(manoeuvre="hdlc", speed_kmh=70, strategy="dyn", seed=0, mass_kg=2030.0),
        RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="proposed", seed=3,
                  controller_params=(("smc.reaching_gain_lambda_1ps", 14.0),)),
        RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="proposed", seed=3),  # the first again, after others
    ]
    with ServicePair() as pair:
        results = [pair.run(c) for c in configs]
        socket = localbus.socket_path(pair.bus.channel)
        pids = [s.proc.pid for s in pair._services] + [pair._broker.pid]
    for config, result in zip(configs, results, strict=True):
        assert result.cycles > 300
        assert_identical_runs(result, run_in_process(config))
    assert_identical_runs(results[0], results[-1])  # no state leaks from one run into the next
    assert not np.array_equal(results[0].log["y_m"], results[4].log["y_m"]), "the parameter order took effect"
    assert not socket.exists()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


def test_a_refused_order_is_reported_and_the_pair_keeps_working():
    good = RunConfig(manoeuvre="hdlc", speed_kmh=50, strategy="proposed", seed=0)
    # A run configuration with a bad parameter is refused before any order is sent ...
    with pytest.raises(ValueError, match=r"no\.such\.param"):
        RunConfig(manoeuvre="hdlc", speed_kmh=50, controller_params=(("no.such.param", 1.0),))
    with ServicePair() as pair:
        # ... and an order that still carries one (another client of the batch protocol) is refused by the
        # controller process itself, reported with the store's reason, and the pair keeps working.
        with pytest.raises(ServiceError, match=r"no\.such\.param"):
            pair.controller.order({"id": "bad1", "arm": ["--strategy", "proposed", "--param", "no.such.param=1"]}, 30)
        with pytest.raises(ServiceError, match="out of range"):
            pair.controller.order({"id": "bad2", "arm": ["--strategy", "proposed", "--param",
                                                         "smc.reaching_gain_lambda_1ps=150"]}, 30)
        result = pair.run(good)
    assert_identical_runs(result, run_in_process(good))


def _batch(module, channel, lines):
    proc = subprocess.run([sys.executable, "-m", module, "--lockstep", "--batch", "--bus", "local", "--channel",
                           channel, "--no-autostart-hub"], cwd=ROOT, input="".join(lines), capture_output=True,
                          text=True, timeout=60)
    replies = [json.loads(x) for x in proc.stdout.splitlines()[1:]]
    assert proc.stdout.splitlines()[0] == "READY", proc.stderr
    return proc.returncode, replies


def test_batch_services_answer_malformed_orders_with_errors_and_exit_cleanly_at_end_of_input(tmp_path):
    channel = str(tmp_path / "b.sock")
    broker = LocalBrokerProcess(channel)
    try:
        rc, replies = _batch("plant_svc", channel, [
            "not json\n",
            '{"id": 1, "run": ["--manoeuvre", "nope"]}\n',
            '{"id": 2, "run": "--speed 50"}\n',
            '{"id": 3, "run": ["--speed", "fast"]}\n',
        ])
        assert rc == 0
        assert [r["id"] for r in replies] == [None, 1, 2, 3]
        assert all("error" in r for r in replies)
        assert "invalid choice" in replies[1]["error"] and "fast" in replies[3]["error"]

        rc, replies = _batch("controller_svc", channel, [
            '{"id": "a", "arm": ["--strategy", "bogus"]}\n',
            '{"id": "b", "arm": ["--param", "nope=1"]}\n',
            '{"id": "c"}\n',
            '[1, 2]\n',
            '{"id": "d", "arm": ["--strategy", "dyn"]}\n',
            f'{{"id": "e", "end": "{tmp_path / "out"}"}}\n',
        ])
        assert rc == 0
        assert [r["id"] for r in replies] == ["a", "b", "c", None, "d", "e"]
        assert all("error" in r for r in replies[:4])
        assert replies[4] == {"id": "d", "armed": True}
        assert replies[5]["strategy"] == "dyn" and replies[5]["cycles"] == 0
        assert (tmp_path / "out" / "controller_log.npz").exists()
    finally:
        broker.close()


@pytest.mark.parametrize("module", ["plant_svc", "controller_svc"])
def test_batch_needs_lockstep(module):
    proc = subprocess.run([sys.executable, "-m", module, "--batch", "--bus", "virtual"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--batch needs --lockstep" in proc.stderr


def test_a_cycle_the_controller_left_unanswered_fails_the_run_loudly_and_the_pair_recovers():
    long_run = RunConfig(manoeuvre="slalom", speed_kmh=40, strategy="proposed", seed=0)
    with ServicePair() as pair:
        pair.run(RunConfig(manoeuvre="hdlc", speed_kmh=60, seed=0))   # warm: the next run is mid-flight below
        outcome = {}

        def run():
            try:
                outcome["result"] = pair.run(long_run)
            except ServiceError as exc:
                outcome["error"] = str(exc)

        status_id = load_codec().spec("PLANT_STATUS").frame_id
        with open_bus(pair.bus) as watch:
            def plant_cycles(guard_s: float) -> int:
                """PLANT_STATUS frames heard until one arrives (or `guard_s` passes)."""
                deadline = time.monotonic() + scaled(guard_s)
                while time.monotonic() < deadline:
                    msg = watch.bus.recv(0.1)
                    if msg is not None and msg.arbitration_id == status_id:
                        return 1
                return 0

            t = threading.Thread(target=run)
            t.start()
            assert plant_cycles(60), "the run never started cycling"  # mid-flight, by the bus, not by a sleep
            controller_pid = pair.controller.proc.pid
            os.kill(controller_pid, signal.SIGSTOP)
            # Stopped until the plant gives up on an answer (its 1 s reply timeout) and sends its next cycle: the
            # first cycle after the stop may still have its answer, the second cannot.
            try:
                while watch.bus.recv(0) is not None:   # what was sent before the stop
                    pass
                assert plant_cycles(60) + plant_cycles(60) == 2, "the plant never moved on without its answer"
            finally:
                os.kill(controller_pid, signal.SIGCONT)
        t.join(120)
        assert "unanswered" in outcome.get("error", ""), outcome.keys()
        good = RunConfig(manoeuvre="hdlc", speed_kmh=60, strategy="dyn", seed=2)
        assert_identical_runs(pair.run(good), run_in_process(good))
