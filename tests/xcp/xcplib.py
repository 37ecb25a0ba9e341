"""Test rig for the XCP slave: a local bus, the controller as its own process, the plant stepped by the test.

* ``LocalBroker``: a private local-bus broker (a socket in the test's tmp dir), stopped by its PID.
* ``ControllerProcess``: ``python -m controller_svc --lockstep`` (or real time) on that bus; ready when it prints READY
  (a handshake, no sleeps); stopped with SIGTERM (it then writes its controller_log.npz), killed by PID if
  it does not stop.
* ``SteppedPlant``: the real plant (``plant_svc.node.PlantNode``) in the test process, the time master of the
  lockstep: ``step()`` sends one cycle's sensor frames and returns when the controller's CTRL_STATUS for that
  cycle arrived, so the test decides exactly which cycles run between two XCP commands.
* ``pyxcp_master``: a pyxcp ``Master`` configured as a user would, from a ``pyxcp_conf.py`` traitlets file
  (interface ``hil_local``, the XCP CAN IDs of the DBC).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil import localbus
from hil.bus import LocalBrokerProcess
from hil.contract import load_codec
from tests.conftest import ROOT, scaled

XCP_CMD, XCP_RES = 0x7E0, 0x7E1


class LocalBroker:
    def __init__(self, tmp_path: Path):
        self.channel = str(tmp_path / "can.sock")
        self.proc = LocalBrokerProcess(self.channel)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def close(self) -> None:
        self.proc.close()


class ControllerProcess:
    def __init__(self, channel: str, out_dir: Path, *extra: str, strategy: str = "proposed", env=None,
                 lockstep: bool = True):
        self.out_dir = out_dir
        self.stderr_path = out_dir.parent / f"{out_dir.name}.stderr"
        self._stderr = self.stderr_path.open("w")
        argv = [sys.executable, "-m", "controller_svc", *(["--lockstep"] if lockstep else []), "--strategy", strategy,
                "--bus", "local", "--channel", channel, "--no-autostart-hub", "--out", str(out_dir), *extra]
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=self._stderr, text=True, env=env)
        line = self.proc.stdout.readline().strip()
        if line != "READY":
            self.kill()
            raise RuntimeError(f"the controller did not start ({line!r}): {self.last_words()}")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def describe(self) -> str:
        state = "running" if self.alive() else f"exited with {self.proc.returncode}"
        return f"controller pid {self.proc.pid} {state}; stderr: {self.last_words()}"

    def last_words(self) -> str:
        with contextlib.suppress(OSError):
            return self.stderr_path.read_text()[-3000:]
        return ""

    def stop(self, timeout_s: float = 20.0) -> dict[str, np.ndarray]:
        """SIGTERM, wait for the exit, return the controller's per-cycle log."""
        if self.alive():
            os.kill(self.proc.pid, signal.SIGTERM)
        self.proc.wait(timeout_s)
        out = self.proc.stdout.read()
        self._stderr.close()
        assert self.proc.returncode == 0, f"controller exit {self.proc.returncode}: {out} {self.last_words()}"
        with np.load(self.out_dir / "controller_log.npz") as data:
            return {k: data[k] for k in data.files}

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)
        if not self._stderr.closed:
            self._stderr.close()


@dataclass
class Answer:
    cycle: int
    values: dict[str, dict[str, float]]   # decoded controller frames of the cycle, by message name

    @property
    def param_version(self) -> int:
        return int(self.values["CTRL_STATUS"]["ParamVersion"])

    @property
    def steer_deg(self) -> tuple[float, ...]:
        from hil.core.signals import STEER_CMD

        return tuple(self.values["STEER_CMD"][k] for k in STEER_CMD)


class SteppedPlant:
    """The plant as the lockstep time master, stepped by the test one cycle at a time."""

    def __init__(self, channel: str, *, manoeuvre: str = "hdlc", speed_kmh: float = 60.0, timeout_s: float = 10.0,
                 diagnose=None, bus=None):
        from evaluation.runner import RunConfig, make_plant
        from plant_svc.core.manoeuvres import get_scenario
        from plant_svc.node import PlantNode

        self.codec = load_codec()
        config = RunConfig(manoeuvre=manoeuvre, speed_kmh=speed_kmh, seed=0, noise=False, strategy="proposed")
        self.node = PlantNode(make_plant(config), self.codec)
        self.node.start(scenario=get_scenario(manoeuvre), entry_speed_mps=config.entry_speed_mps, mu=None,
                        mu_est_bias=0.0, seed=0, noise=False)
        self.bus = bus if bus is not None else localbus.LocalBus(channel)   # any python-can bus (socketcan)
        self.timeout_s = timeout_s
        self.status_id = self.codec.spec("CTRL_STATUS").frame_id
        self.ctrl_ids = {s.frame_id: s.name for s in self.codec.sent_by("CONTROLLER")}
        self.answers: list[Answer] = []
        self.xcp_frames_seen = 0
        self.diagnose = diagnose     # () -> str: what to add to a timeout (the controller's state, its stderr)

    def step(self, n: int = 1) -> list[Answer]:
        import can

        from hil.bus import send_burst

        out = []
        for _ in range(n):
            cycle = self.node.cycle
            frames = self.node.sensor_frames()
            send_burst(self.bus, [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames])
            got: dict[str, dict[str, float]] = {}
            import time
            deadline = time.monotonic() + self.timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    extra = self.diagnose() if self.diagnose is not None else ""
                    raise TimeoutError(f"no controller answer to cycle {cycle} within {self.timeout_s:g} s; {extra}")
                msg = self.bus.recv(left)
                if msg is None:
                    continue
                if msg.arbitration_id in (XCP_CMD, XCP_RES):
                    self.xcp_frames_seen += 1
                    continue
                if msg.arbitration_id not in self.ctrl_ids:
                    continue
                self.node.on_frame(msg.arbitration_id, bytes(msg.data), 0)
                got[self.ctrl_ids[msg.arbitration_id]] = self.codec.db.decode_message(
                    msg.arbitration_id, bytes(msg.data), decode_choices=False)
                if msg.arbitration_id == self.status_id and int(got["CTRL_STATUS"]["CycleEcho"]) == cycle % 65536:
                    break
            if self.node.finished:
                self.node.idle()
            else:
                self.node.advance()
            answer = Answer(cycle, got)
            self.answers.append(answer)
            out.append(answer)
        return out

    def close(self) -> None:
        self.bus.shutdown()


def write_pyxcp_config(path: Path, channel: str, *, timeout_s: float = 2.0, interface: str = "hil_local") -> Path:
    """A user's pyxcp_conf.py for this controller (the same text README "Calibrate with an XCP tool" shows);
    ``interface``: the python-can interface (``socketcan`` on a real vcan0)."""
    path.write_text(textwrap.dedent(f"""\
        c = get_config()  # noqa: F821 (traitlets provides it)
        c.Transport.layer = "CAN"
        c.Transport.timeout = {timeout_s!r}
        c.Transport.Can.interface = {interface!r}
        c.Transport.Can.channel = {channel!r}
        c.Transport.Can.can_id_master = 0x7E0
        c.Transport.Can.can_id_slave = 0x7E1
        c.Transport.Can.bitrate = 500000
        """))
    return path


def pyxcp_application(config_file: Path):
    """pyxcp's application object from a config file, as ``pyxcp.cmdline.ArgumentParser`` builds it for a
    script from ``-c pyxcp_conf.py``; made the global one, which pyxcp's DAQ policies look up when built."""
    from pyxcp import config as pyxcp_config

    app = pyxcp_config.PyXCP()
    app.initialize(["pyxcp", "-c", str(config_file), "--log_level", "WARN"])
    app.start()
    pyxcp_config.set_application(app)
    return app


def pyxcp_master(config, policy=None):
    """A pyxcp Master from a config file or an application (``policy``: a pyxcp DAQ policy)."""
    from pyxcp.master import Master

    app = pyxcp_application(config) if isinstance(config, Path) else config
    return Master(app.transport.layer, config=app, policy=policy)


class BusListener:
    """A node on the bus that keeps every frame in arrival order (its own thread), decoding CTRL_STATUS;
    ``wait_for`` waits for a state of what was received (the timeout only guards against a hang)."""

    def __init__(self, channel: str):
        import threading

        self.codec = load_codec()
        self.status_id = self.codec.spec("CTRL_STATUS").frame_id
        self.bus = localbus.LocalBus(channel)
        self.frames: list[tuple[int, bytes]] = []
        self.statuses: list[tuple[int, dict[str, float]]] = []   # (index in frames, decoded CTRL_STATUS)
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bus-listener", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            if msg is None:
                continue
            data = bytes(msg.data)
            with self._cond:
                self.frames.append((msg.arbitration_id, data))
                if msg.arbitration_id == self.status_id:
                    values = self.codec.db.decode_message(self.status_id, data, decode_choices=False)
                    self.statuses.append((len(self.frames) - 1, values))
                self._cond.notify_all()

    def wait_for(self, predicate, what: str, guard_s: float = 120.0):
        """Wait until ``predicate(self)`` is true (called with the lock held) and return its value."""
        with self._cond:
            value = self._cond.wait_for(lambda: predicate(self), scaled(guard_s))
            if not value:
                raise TimeoutError(f"the bus never showed {what} ({len(self.frames)} frames, "
                                   f"{len(self.statuses)} CTRL_STATUS)")
            return value

    def snapshot(self) -> tuple[list[tuple[int, bytes]], list[tuple[int, dict[str, float]]]]:
        with self._cond:
            return list(self.frames), list(self.statuses)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()
