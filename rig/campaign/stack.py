"""One fault run's processes: private buses (local bus brokers, instant or timed, or loopback hubs), the services
(each ``python -m hil.proc MODULE ...`` through hil.supervise, so it dies with the campaign), bus observers; all
stopped by PID, even when the run fails. And what is read from them afterwards: the recording, the tracebacks, the
services' own per-cycle records."""

from __future__ import annotations

import itertools
import os
import threading
import time
from pathlib import Path

import numpy as np

from hil import supervise
from hil.bus import HubProcess, LocalBrokerProcess
from hil.contract import load_codec
from hil.core.codec import Codec
from hil.core.types import PlantFlags, PlantMode
from hil.faults.core.spec import CYCLE_NS
from hil.hub import hub_url
from hil.hubclient import HubBus
from hil.localbus import LocalBus
from hil.recording.reader import RecordingReadError, scan
from hil.timing import load_timing
from rig.campaign import judge as fa
from rig.campaign.cases import KILL_AT

_RUNS = itertools.count()


def ready(child: supervise.Child, marker: str, timeout_s: float) -> str:
    """`child`'s line containing `marker`; RuntimeError (with its stderr's tail) when it exits or stays silent."""
    line = child.wait_line(marker, timeout_s)
    if line is not None:
        return line
    if not child.alive:
        raise RuntimeError(f"{child.name} exited ({child.returncode}) before {marker!r}: "
                           f"{child.stderr_text()[-800:]}")
    raise RuntimeError(f"{child.name} printed no {marker!r} within {timeout_s:.0f} s: {child.stderr_text()[-800:]}")


class Observer:
    """A bus node that records every frame (receipt time, ID, data), reconnecting across broker restarts, and
    follows the plant's cycle counter (PLANT_STATUS, decoded through the contract)."""

    def __init__(self, bus, codec: Codec):
        self.bus = bus
        self.frames: list[tuple[int, int, bytes]] = []
        self.status_id = codec.spec("PLANT_STATUS").frame_id
        self._status = codec.layouts["PLANT_STATUS"]
        self.last_counter = -1
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            data = bytes(msg.data)
            # A timed local bus stamps each frame with its end on the wire (the broker's CLOCK_MONOTONIC): exact
            # where the receipt would add this thread's latency.
            self.frames.append((getattr(msg, "wire_ns", None) or time.monotonic_ns(), msg.arbitration_id, data))
            if msg.arbitration_id == self.status_id and len(data) == 8:
                self.last_counter = self._status.unpack(data)["CycleCounter"]

    def first_status_ns(self, timeout_s: float) -> int | None:
        """When the first PLANT_STATUS arrived (waiting for it up to `timeout_s`), or None."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            first = next((t for t, fid, _ in list(self.frames) if fid == self.status_id), None)
            if first is not None:
                return first
            time.sleep(0.002)
        return None

    def wait_cycle(self, cycle: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.last_counter >= cycle:
                return True
            time.sleep(0.002)
        return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


class Stack:
    """One fault run's processes, started and stopped here (by PID, even on failure)."""

    def __init__(self, workdir: Path, mode: str, *, rt: bool, backend: str = "local", bitrate_bps: int = 0,
                 seed: int | None = None):
        self.backend = backend
        self.bitrate_bps = bitrate_bps   # the local buses: 0 instant, else timed (hil.core.canbus)
        self.seed = seed
        self.workdir = workdir
        self.mode = mode
        self.lockstep = mode == "lockstep"
        self.rt = rt
        self.codec = load_codec()
        tag = f"fc{os.getpid()}x{next(_RUNS)}"
        self.main, self.svc = tag, f"{tag}s"
        self.brokers: dict[str, object] = {}
        self.services: dict[str, supervise.Child] = {}
        self.observers: list[Observer] = []
        self.hub_ports: dict[str, int] = {}

    def broker(self, channel: str) -> None:
        if self.backend == "hub":
            self.brokers[channel] = HubProcess("127.0.0.1", self._hub_port(channel))
        else:
            self.brokers[channel] = LocalBrokerProcess(channel, bitrate_bps=self.bitrate_bps,
                                                       seed=self.seed if self.bitrate_bps else None)

    def _hub_port(self, channel: str) -> int:
        return self.hub_ports.setdefault(channel, supervise.free_port())

    def bus_args(self, channel: str) -> list[str]:
        if self.backend == "hub":
            return ["--bus", "hub", "--hub-port", str(self._hub_port(channel)), "--no-autostart-hub"]
        return ["--bus", "local", "--channel", channel, "--no-autostart-hub"]

    def observer(self, channel: str) -> Observer:
        """A bus node on `channel` that records every frame and outlives a restart of the broker or hub."""
        if self.backend == "hub":
            bus = HubBus(hub_url("127.0.0.1", self._hub_port(channel)), reconnect_s=60.0)
        else:
            bus = LocalBus(channel, reconnect_s=60.0)
        obs = Observer(bus, self.codec)
        self.observers.append(obs)
        return obs

    def controller_argv(self, channel: str) -> list[str]:
        argv = ["controller_svc", "--strategy", "proposed", *self.bus_args(channel)]
        if self.lockstep:
            argv.append("--lockstep")
        elif not self.rt:
            argv.append("--no-rt")
        return argv

    def plant_argv(self, channel: str, cycles: int) -> list[str]:
        argv = ["plant_svc", "--manoeuvre", "hdlc", "--speed", "60", "--no-noise", "--cycles", str(cycles),
                *self.bus_args(channel)]
        if self.lockstep:
            argv.append("--lockstep")
        return argv

    def start(self, name: str, argv: list[str], marker: str | None = "READY", timeout_s: float = 60.0
              ) -> supervise.Child:
        """`python -m` `argv` as service `name` (its stderr in a file of the work directory), ready once it
        printed `marker` (None: at once)."""
        s = supervise.start(name, supervise.module_argv(*argv),
                            stderr=self.workdir / f"{name}.{next(_RUNS)}.stderr")
        self.services[name] = s
        if marker:
            ready(s, marker, timeout_s)
        return s

    def start_loop(self, recorder_argv: list[str], controller_argv: list[str], plant_argv: list[str]):
        """The main bus with an observer, the recorder and the controller (both ready), then the plant; returns
        (observer, controller, plant) once the plant has reached the fault's cycle KILL_AT."""
        self.broker(self.main)
        obs = self.observer(self.main)
        self.start("recorder", recorder_argv, marker=None)
        ctrl = self.start("controller", controller_argv, marker=None)
        ready(self.services["recorder"], "READY", 60)
        ready(ctrl, "READY", 60)
        plant = self.start("plant", plant_argv, marker=None)
        if not obs.wait_cycle(KILL_AT, 120):
            raise RuntimeError("the plant did not reach the fault's cycle")
        return obs, ctrl, plant

    def run_out(self, plant: supervise.Child, cycles: int) -> str:
        """Wait for the plant to run its `cycles` and the last answers to reach the observers; '' when it ended
        well, else why not."""
        plant.proc.wait(cycles * (1.2 if self.lockstep else 0.05) + 120)
        time.sleep(0.1)   # the last answers reach the observers
        if plant.proc.returncode != 0:
            return f"plant exited {plant.proc.returncode}: {plant.stderr_text()[-500:]}"
        return ""

    def close(self) -> list[supervise.Child]:
        """Observers, services and brokers stopped; returns the services."""
        services = list(self.services.values())
        for obs in self.observers:
            obs.close()
        supervise.stop_all(services, timeout_s=10)
        for b in self.brokers.values():
            b.close()
        return services


def own_timeline(directory: Path) -> fa.Timeline | None:
    """The services' own per-cycle view (what each decided, whether or not the bus carried it): the controller's
    timing record (`--timing-out`: cycle, mode, flags; compute start as the cycle's time) and the plant's log
    (`--out`: safe and command_held; row k, sampled at the start of cycle k, describes interval k - 1). A cycle the
    controller ran twice keeps what it did at that cycle's time: the later run replaces the first only when it
    started within a cycle of it (the plant's frames just after its deadline timer ran), not the late replay of
    frames held up on the bus."""
    try:
        ctrl = load_timing(directory, "controller")
        with np.load(directory / "plant_log.npz") as data:
            plant = {k: data[k] for k in ("t_s", "safe", "command_held")}
    except (OSError, KeyError, ValueError):
        return None
    tl = fa.Timeline()
    last = round(float(plant["t_s"][-1]) / 0.01) if len(plant["t_s"]) else -1
    for c, mode, flags, t in zip(ctrl["cycle"], ctrl["mode"], ctrl["flags"], ctrl["start_ns"], strict=True):
        c, t = int(c), int(t)
        first = tl.status_t_ns.get(c)
        if c <= last and (first is None or t - first < CYCLE_NS):   # after the plant's last cycle: not the run
            tl.ctrl[c] = (int(mode), int(flags))
            tl.status_t_ns.setdefault(c, t)
    for t_s, safe, held in zip(plant["t_s"], plant["safe"], plant["command_held"], strict=True):
        k = round(float(t_s) / 0.01)
        flags = (PlantFlags.COMMAND_TIMEOUT if safe else 0) | (PlantFlags.COMMAND_HELD if held else 0)
        tl.plant[k - 1] = (int(PlantMode.SAFE if safe else PlantMode.RUNNING), int(flags))
    return tl if tl.ctrl and tl.plant else None


def recording_valid(directory: Path) -> bool | None:
    """Every MCAP file in `directory` reads to its footer and holds messages."""
    files = sorted(directory.glob("*.mcap"))
    if not files:
        return False
    try:
        return all((r := scan(f)).finished and not r.truncated and r.messages > 0 for f in files)
    except (RecordingReadError, OSError, ValueError):
        return False


def tracebacks(services) -> bool:
    """Whether a traceback reached any service's stdout or stderr."""
    return any("Traceback" in s.stderr_text() or any("Traceback" in line for line in s.lines) for s in services)
