"""Helpers of the recording tests: a 100 Hz frame exchange on a private local bus, an independent reader,
the recorder as a process, schema validation with jsonschema."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import jsonschema

from hil.bus import BusConfig, open_bus
from hil.recording import format as F
from hil.recording.reader import ReadResult, read
from tests.conftest import ROOT, scaled


def wait_for(cond, timeout_s=20.0, what="condition"):
    """Poll ``cond`` until it returns something true (returned) or ``timeout_s`` passes (fails naming ``what``)."""
    deadline = time.monotonic() + scaled(timeout_s)
    while True:
        value = cond()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


class Reader:
    """An independent bus reader (python-can's hil_local interface) that keeps (time, id, data) of every frame."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="hil_local", channel=channel)
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            if msg is not None:
                with self._lock:
                    self.frames.append((time.time(), msg.arbitration_id, bytes(msg.data)))

    def snapshot(self) -> list[tuple[float, int, bytes]]:
        with self._lock:
            return list(self.frames)

    def count(self) -> int:
        with self._lock:
            return len(self.frames)

    def wait_for(self, n_more: int, timeout_s: float = 60.0) -> None:
        target = self.count() + n_more
        deadline = time.monotonic() + scaled(timeout_s)
        while self.count() < target:
            assert time.monotonic() < deadline, f"the bus carried {self.count()} of {target} frames in {timeout_s} s"
            time.sleep(0.02)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


class Exchange:
    """Plant and controller sides of the contract (hil.exchange) at 100 Hz on a private local bus."""

    def __init__(self, channel: str, cycles: int = 6000):
        self.handle = open_bus(BusConfig(backend="local", channel=channel))  # starts the broker, stays a reader
        self.procs: list[subprocess.Popen] = []
        bus = ["--bus", "local", "--channel", channel, "--no-autostart-hub"]
        ctrl = self._spawn(["-m", "hil.exchange", "--role", "controller", "--cycles", str(cycles),
                            "--idle-timeout", "60", *bus])
        line = ctrl.stdout.readline().strip()
        assert line == "READY", f"exchange controller: {line!r} {ctrl.stderr.read() if ctrl.poll() else ''}"
        self._spawn(["-m", "hil.exchange", "--role", "plant", "--cycles", str(cycles), *bus])

    def _spawn(self, argv):
        p = subprocess.Popen([sys.executable, *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)
        self.handle.close()


class RecorderProcess:
    """`hil record` as its own process; `path` is the file it announced with READY."""

    def __init__(self, channel: str, out: Path, *extra: str, env: dict | None = None):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil_cli", "record", "--bus", "local", "--channel", channel,
             "--no-autostart-hub", "--out", str(out), *extra],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env or os.environ.copy())
        self.stderr_lines: list[str] = []
        threading.Thread(target=self._pump_stderr, daemon=True).start()
        line = self.proc.stdout.readline().strip()
        assert line.startswith("READY "), f"recorder: {line!r}; stderr: {self.stderr_lines[-10:]}"
        self.path = Path(line.split(" ", 1)[1])

    def _pump_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr_lines.append(line.rstrip("\n"))

    def stop(self, timeout_s: float = 30.0, *, returncode: int = 0) -> dict:
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == returncode, (self.proc.returncode, self.stderr_lines[-10:])
        return json.loads(out.strip().splitlines()[-1])

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def raw_frames(path: Path) -> list[tuple[int, int, bytes]]:
    """(bus time ns, id, data) of every /can/raw message."""
    out = []
    for m in read(path, topics=[F.RAW_TOPIC]):
        doc = m.json()
        out.append((doc["timestamp_ns"], doc["id"], F.raw_frame_data(doc)))
    return out


def assert_same_frames(got: list[can.Message], want: list[dict], *, tol_s: float = 1e-6, relative=False):
    """python-can messages read back from an export are the recorded /can/raw frames (``want``: their JSON)."""
    assert len(got) == len(want) > 0
    t0_got, t0_want = got[0].timestamp, want[0]["timestamp_ns"] / 1e9
    for g, w in zip(got, want, strict=True):
        assert g.arbitration_id == w["id"]
        assert g.is_extended_id == w["is_extended"]
        assert bytes(g.data) == base64.b64decode(w["data"])
        assert g.dlc == w["dlc"]
        if relative:
            assert abs((g.timestamp - t0_got) - (w["timestamp_ns"] / 1e9 - t0_want)) <= tol_s
        else:
            assert abs(g.timestamp - w["timestamp_ns"] / 1e9) <= tol_s


def align(recorded: list[tuple[int, bytes]], seen: list[tuple[int, bytes]]) -> int:
    """Index in ``seen`` where ``recorded`` starts (CRC and alive counter make short runs of frames unique)."""
    head = recorded[:22]
    for i in range(len(seen) - len(head) + 1):
        if seen[i:i + len(head)] == head:
            return i
    raise AssertionError("the recording's first frames are not in what the independent reader saw")


def validate_all(path: Path) -> dict[str, int]:
    """Validate every message against its channel's JSON schema; returns the count per topic."""
    res = ReadResult()
    validators: dict[str, jsonschema.protocols.Validator] = {}
    counts: dict[str, int] = {}
    for m in read(path, result=res):
        v = validators.get(m.topic)
        if v is None:
            ch = next(c for c in res.channels.values() if c.topic == m.topic)
            schema = json.loads(res.schemas[ch.schema_id].data)
            assert res.schemas[ch.schema_id].encoding == "jsonschema" and ch.message_encoding == "json"
            cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
            cls.check_schema(schema)
            v = validators[m.topic] = cls(schema)
        v.validate(json.loads(m.data))
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts
