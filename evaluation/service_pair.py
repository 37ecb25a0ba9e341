"""One run over the real service pair: a controller process and a plant process on a real bus.

`run_service_pair` starts `hil controller run` and `hil plant run` as separate processes on the same bus
(vcan0 or the loopback hub, started here if needed), waits for the plant to finish the manoeuvre, stops the
controller, and loads both logs into the same `RunResult` as `run_in_process` gives. In lockstep the two are
bit-identical for the same configuration.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from evaluation.runner import RunConfig, RunResult
from hil.bus import BusConfig, open_bus
from hil.run_files import read_run_log, read_run_summary


def _plant_argv(config: RunConfig, out: Path, lockstep: bool) -> list[str]:
    argv = ["--manoeuvre", config.manoeuvre, "--seed", str(config.seed), "--mu-bias", repr(config.mu_est_bias),
            "--out", str(out)]
    if config.speed_kmh is not None:
        argv += ["--speed", repr(config.speed_kmh)]
    if config.mu is not None:
        argv += ["--mu", repr(config.mu)]
    if config.mass_kg is not None:
        argv += ["--mass", repr(config.mass_kg)]
    if not config.noise:
        argv.append("--no-noise")
    if lockstep:
        argv.append("--lockstep")
    return argv


def _controller_argv(config: RunConfig, out: Path, lockstep: bool) -> list[str]:
    argv = ["--strategy", config.strategy, "--out", str(out), "--idle-timeout", "30"]
    for name, value in config.controller_params:
        argv += ["--param", f"{name}={value!r}"]
    if lockstep:
        argv.append("--lockstep")
    return argv


def run_service_pair(config: RunConfig, *, bus: BusConfig | None = None, lockstep: bool = True,
                     timeout_s: float = 600.0, workdir: str | Path | None = None) -> RunResult:
    bus = bus or BusConfig()
    with open_bus(bus) as handle:  # starts the hub when needed, and keeps it up for both processes
        common = ["--bus", handle.backend, "--channel", bus.channel, "--hub-host", bus.hub_host,
                  "--hub-port", str(bus.hub_port), "--no-autostart-hub"]
        with tempfile.TemporaryDirectory(prefix="hil-run-", dir=workdir) as tmp:
            out = Path(tmp)
            controller = subprocess.Popen(
                [sys.executable, "-m", "controller_svc", *_controller_argv(config, out, lockstep), *common],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                if controller.stdout.readline().strip() != "READY":
                    raise RuntimeError(f"the controller did not start: {controller.stderr.read()[-2000:]}")
                plant = subprocess.run(
                    [sys.executable, "-m", "plant_svc", *_plant_argv(config, out, lockstep), *common],
                    capture_output=True, text=True, timeout=timeout_s)
                if plant.returncode != 0:
                    raise RuntimeError(f"the plant failed ({plant.returncode}): {plant.stderr[-2000:]}")
            finally:
                if controller.poll() is None:
                    controller.terminate()
                try:
                    controller.communicate(timeout=30)
                except subprocess.TimeoutExpired:
                    controller.kill()
                    controller.communicate()
            summary = read_run_summary(out, "plant")
            log = read_run_log(out, "plant")
            clog = read_run_log(out, "controller")
    # The controller also answered the plant's final (FINISHED) frames; keep one row per plant sample.
    n = len(log["t_s"])
    clog = {k: v[:n] for k, v in clog.items()}
    return RunResult(config=config, log=log, controller=clog, passed=summary["passed"],
                     cone_strikes=summary["cone_strikes"], spun=summary["spun"], completed=summary["completed"],
                     max_abs_beta_rad=float(np.radians(summary["max_abs_beta_deg"])), cycles=summary["stats"]["cycles"],
                     extra={"plant_summary": summary, "off_course": summary["off_course"]})
