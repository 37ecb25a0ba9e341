"""Bus fuzz: random frames on every standard ID and DLC, from a separate process (tests/bus_fuzzer.py),
against a running real-time pair on the local bus, at HIL_BUS_FUZZ_RATE frames/s (default 2000).

Depth. By default a bounded, seeded run: HIL_BUS_FUZZ_FRAMES frames (default 10000, 5 s at 2000/s; at least
10000), enough that every ID 0x000-0x7FF, every DLC 0-8 in every class of ID, and on every contract message a
wrong DLC, a bad CRC and a valid CRC come up (asserted). HIL_BUS_FUZZ_S=60 fuzzes for that many seconds instead
(the full depth, ~120000 frames; ``benchmarks/bench_fuzz.py`` runs it). HIL_BUS_FUZZ_SEED sets the fuzzer's seed
(default: a fresh one); the test prints the seed it used, and the same seed and frame count send the same frames.

The pair: a private local-bus broker (``python -m hil.localbus`` on a unique channel), the controller
(``python -m controller_svc``, real time, XCP on as by default) and the plant (``python -m plant_svc``, real time,
a slow slalom that runs for minutes), each its own process; a listener in this process watches CTRL_STATUS and
PLANT_STATUS. Readiness by handshakes only: the controller's READY line, the plant's first frames, the fuzzer's
READY line, the fuzzer's end marker on the bus.

What must hold:

* both services live through the fuzz: still running when it ends, exit 0 on SIGTERM, no traceback or internal
  error on their stderr;
* the loop returns to NORMAL within a few cycles of the fuzzer's last frame (its marker): CtrlMode NORMAL
  (3 valid cycles recover from DEGRADED, CONTROL.md) and PlantMode RUNNING within ``RECOVERY_CYCLES``, and stays
  so over the next ``STEADY_CYCLES``;
* every rejection is counted. Each service writes its receive monitor's counters into its ``*_summary.json``
  (``rx``: unknown_id, unwatched, per watched message good and per-status errors). They are checked against the
  fuzzer's own count of what it sent (from the DBC and hil.core.e2e), less ``D``, the frames the broker dropped for
  that reader (its per-client count, logged as "clientN left after X frames in, Y dropped for it"; the client is
  recognised by X, which must equal the service's own frames_sent). For each message a service reads, with the
  fuzzer's F frames on its ID of which ``wrong_dlc`` had the wrong DLC, ``bad_crc`` the right DLC and a wrong
  E2E CRC, and P the right DLC and a valid CRC (by chance or crafted):

  - DLC errors in [wrong_dlc - D, wrong_dlc] and CRC errors in [bad_crc - D, bad_crc]: the genuine sender always
    sends the right DLC and a valid CRC, and the local bus does not corrupt frames, so only the fuzzer's frames
    can fail these checks, and each delivered one does;
  - range + counter errors <= P + P + D: a fuzz frame reaches the range and counter checks only with a valid CRC
    (P of them); a genuine frame is refused only by its alive counter, and only when the counter state was moved
    since the previous genuine frame, by a CRC-valid fuzz frame (which sets the last counter whether accepted or
    refused as a jump; at most one genuine frame is refused per such fuzz frame, as the refusal resynchronises
    the counter) or by a genuine frame the broker dropped (D);
  - so all rejections on the watched IDs lie in [F - P - D, F + P + D];
  - unknown_id in [U - D, U], U the fuzzer's frames on IDs outside the DBC: nothing else sends such IDs;
  - unwatched (DBC IDs the service does not read) in [E - D, E]: for the controller E is the fuzzer's frames on
    the plant-read IDs and on XCP_RES (XCP_CMD goes to the XCP slave, not the monitor); for the plant E is the
    fuzzer's frames on the controller-read IDs and on both XCP IDs, plus the XCP_RES answers the controller sent
    (its frames_sent less 4 per cycle).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil import localbus
from hil.contract import load_codec
from hil.core.types import CtrlMode, PlantMode
from tests.conftest import ROOT, scaled

pytestmark = pytest.mark.slow

DURATION_S = float(os.environ["HIL_BUS_FUZZ_S"]) if os.environ.get("HIL_BUS_FUZZ_S") else None
FRAMES = int(os.environ.get("HIL_BUS_FUZZ_FRAMES", "10000"))
RATE_HZ = float(os.environ.get("HIL_BUS_FUZZ_RATE", "2000"))
SEED = int(os.environ["HIL_BUS_FUZZ_SEED"]) if os.environ.get("HIL_BUS_FUZZ_SEED") else secrets.randbits(32)
RECOVERY_CYCLES = 20     # CTRL_STATUS / PLANT_STATUS frames after the marker by which the loop is NORMAL again
STEADY_CYCLES = 100      # ... and stays NORMAL / RUNNING for this many more
STARTUP_S = 60.0         # guards against a hang only (handshakes decide)
# What is checked here is the answer to malformed frames, not punctuality: a VM stall of up to ~100 ms on a busy
# machine made a late frame degrade the loop in its steady window. The deadlines get that much slack (the timing
# suites measure lateness); a rejected frame still degrades the controller at once.
TIMING_SLACK = {"controller": ["--deadline-ms", "120"], "plant": ["--command-timeout", "12"]}
# The plant's manoeuvre must outlast start-up, fuzz and recovery: a slalom at 5 km/h runs ~220 s.
PLANT_ARGV = ["--manoeuvre", "slalom", "--speed", "5", "--no-noise"]
LEFT = re.compile(r"([\w.-]+) left after (\d+) frames in, (\d+) dropped for it")


class LineReader:
    """A process's stdout lines on a queue (a thread), so waiting for a ready line has a guard."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        self._thread = threading.Thread(target=self._run, args=(proc,), daemon=True)
        self._thread.start()

    def _run(self, proc):
        for line in proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_for(self, predicate, guard_s: float) -> str:
        deadline = time.monotonic() + scaled(guard_s)
        while True:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise TimeoutError(f"no matching line within {guard_s:g} s; seen {self.seen[-5:]}") from None
            if line is None:
                raise EOFError(f"the process closed its output; seen {self.seen[-5:]}")
            self.seen.append(line)
            if predicate(line):
                return line


class StatusListener:
    """A node on the bus recording, in arrival order, the decoded mode of every 8-byte CTRL_STATUS and PLANT_STATUS
    and where the fuzzer's end marker came. During the fuzz these include the fuzzer's frames on those IDs;
    the checks use only frames from before the fuzz and after its marker (the fuzzer's last frame)."""

    def __init__(self, channel: str, marker_id: int, marker: bytes):
        self.codec = load_codec()
        self.ctrl_id = self.codec.spec("CTRL_STATUS").frame_id
        self.plant_id = self.codec.spec("PLANT_STATUS").frame_id
        self.marker_id, self.marker = marker_id, marker
        self.ctrl: list[int] = []      # CtrlMode per CTRL_STATUS
        self.plant: list[int] = []     # PlantMode per PLANT_STATUS
        self.marker_at: tuple[int, int] | None = None   # (len(ctrl), len(plant)) when the marker came
        self.frames = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.bus = localbus.LocalBus(channel)
        self._thread = threading.Thread(target=self._run, name="status-listener", daemon=True)
        self._thread.start()

    def _mode(self, frame_id, data, signal_name):
        values = self.codec.db.decode_message(frame_id, data, decode_choices=False)
        return int(values[signal_name])

    def _run(self):
        while not self._stop.is_set():
            msg = self.bus.recv(0.1)
            if msg is None:
                continue
            data = bytes(msg.data)
            with self._cond:
                self.frames += 1
                if msg.arbitration_id == self.ctrl_id and len(data) == 8:
                    self.ctrl.append(self._mode(self.ctrl_id, data, "CtrlMode"))
                elif msg.arbitration_id == self.plant_id and len(data) == 8:
                    self.plant.append(self._mode(self.plant_id, data, "PlantMode"))
                elif msg.arbitration_id == self.marker_id and data == self.marker and self.marker_at is None:
                    self.marker_at = (len(self.ctrl), len(self.plant))
                self._cond.notify_all()

    def wait_for(self, predicate, what: str, guard_s: float = 60.0):
        with self._cond:
            if not self._cond.wait_for(lambda: predicate(self), scaled(guard_s)):
                raise TimeoutError(f"the bus never showed {what} ({len(self.ctrl)} CTRL_STATUS, "
                                   f"{len(self.plant)} PLANT_STATUS, {self.frames} frames)")

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def _tail_normal(n: int):
    return lambda s: (len(s.ctrl) >= n and all(m == CtrlMode.NORMAL for m in s.ctrl[-n:])
                      and len(s.plant) >= n and all(m == PlantMode.RUNNING for m in s.plant[-n:]))


def _stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    """SIGTERM by PID, then SIGKILL if it does not exit."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def _recovery(modes: list[int], good: int) -> int | None:
    """Index of the first frame from which every mode is ``good``."""
    for i in range(len(modes)):
        if all(m == good for m in modes[i:]):
            return i
    return None


def _check_monitor(who: str, rx: dict, sent: dict, watched: list[str], drops: int) -> dict:
    """The bounds of the module docstring for one service's watched messages; returns the totals."""
    total = {"rejected": 0, "fuzz_frames": 0, "crc_ok": 0}
    for name in watched:
        got, fz = rx["messages"][name], sent["messages"][name]
        assert fz["wrong_dlc"] - drops <= got["dlc"] <= fz["wrong_dlc"], (who, name, got, fz, drops)
        assert fz["bad_crc"] - drops <= got["crc"] <= fz["bad_crc"], (who, name, got, fz, drops)
        deeper = got["range"] + got["counter_freeze"] + got["counter_jump"]
        assert deeper <= 2 * fz["crc_ok"] + drops, (who, name, got, fz, drops)
        rejected = got["dlc"] + got["crc"] + deeper
        assert fz["frames"] - fz["crc_ok"] - drops <= rejected <= fz["frames"] + fz["crc_ok"] + drops, (who, name)
        total["rejected"] += rejected
        total["fuzz_frames"] += fz["frames"]
        total["crc_ok"] += fz["crc_ok"]
    # the per-status totals are the sums over the messages
    for status in ("dlc", "crc", "range", "counter_freeze", "counter_jump"):
        assert rx["errors"][status] == sum(rx["messages"][n][status] for n in watched), (who, status)
    return total


def test_random_frames_on_every_id_and_dlc_leave_the_pair_running_and_every_rejection_counted(tmp_path):
    from hil.telemetry.session import free_base_port
    from tests.bus_fuzzer import MARKER, MARKER_ID

    if DURATION_S is not None:
        assert 1 <= DURATION_S <= 150, "HIL_BUS_FUZZ_S must lie in [1, 150] (the plant's manoeuvre lasts ~220 s)"
        depth, fuzz_s = ["--seconds", str(DURATION_S)], DURATION_S
    else:
        # the ID sweep takes a quarter of the frames: 10000 frames sweep all 0x800 IDs for any seed
        assert 10_000 <= FRAMES <= 150 * RATE_HZ, "HIL_BUS_FUZZ_FRAMES must lie in [10000, 150 s x rate]"
        depth, fuzz_s = ["--frames", str(FRAMES)], FRAMES / RATE_HZ
    print(f"bus fuzz: {' '.join(depth)} at {RATE_HZ:g}/s, HIL_BUS_FUZZ_SEED={SEED}")
    channel = f"fuzz-{os.getpid()}-{secrets.token_hex(4)}"
    assert channel != "vcan0"
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(free_base_port()))
    codec = load_codec()
    ctrl_out, plant_out = tmp_path / "controller", tmp_path / "plant"
    logs = {n: (tmp_path / f"{n}.stderr").open("w") for n in ("broker", "controller", "plant", "fuzzer")}
    started: list[subprocess.Popen] = []
    listener = None

    def spawn(name, argv, **kw):
        p = subprocess.Popen(argv, cwd=ROOT, env=env, stderr=logs[name], text=True, **kw)
        started.append(p)
        return p

    def stderr_of(name) -> str:
        if not logs[name].closed:
            logs[name].flush()
        return (tmp_path / f"{name}.stderr").read_text()

    try:
        broker = spawn("broker", [sys.executable, "-m", "hil.localbus", "--channel", channel, "--stdin-lifeline"],
                       stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + STARTUP_S
        while not localbus.broker_reachable(channel):   # the connect is the handshake
            assert broker.poll() is None, stderr_of("broker")
            assert time.monotonic() < deadline, "the broker did not come up"
            time.sleep(0.02)
        controller = spawn("controller", [sys.executable, "-m", "controller_svc", "--bus", "local", "--channel",
                                          channel, "--no-autostart-hub", "--out", str(ctrl_out),
                                          *TIMING_SLACK["controller"]],
                           stdout=subprocess.PIPE)
        ctrl_lines = LineReader(controller)
        ctrl_lines.wait_for(lambda line: line == "READY", STARTUP_S)
        listener = StatusListener(channel, MARKER_ID, MARKER)
        plant = spawn("plant", [sys.executable, "-m", "plant_svc", *PLANT_ARGV, "--bus", "local", "--channel",
                                channel, "--out", str(plant_out), *TIMING_SLACK["plant"]], stdout=subprocess.PIPE)
        LineReader(plant)   # its summary line, read so the pipe never fills
        listener.wait_for(_tail_normal(20), "the loop in NORMAL before the fuzz", STARTUP_S)

        fuzzer = spawn("fuzzer", [sys.executable, os.path.join(ROOT, "tests", "bus_fuzzer.py"), "--channel", channel,
                                  *depth, "--rate", str(RATE_HZ), "--seed", str(SEED)], stdout=subprocess.PIPE)
        fz_lines = LineReader(fuzzer)
        fz_lines.wait_for(lambda line: line == "READY", STARTUP_S)
        sent = json.loads(fz_lines.wait_for(lambda line: line.startswith("{"), fuzz_s * 3 + 60))
        assert fuzzer.wait(30) == 0, stderr_of("fuzzer")
        assert controller.poll() is None, "the controller died in the fuzz: " + stderr_of("controller")[-3000:]
        assert plant.poll() is None, "the plant died in the fuzz: " + stderr_of("plant")[-3000:]

        listener.wait_for(lambda s: s.marker_at is not None, "the fuzzer's end marker")
        c0, p0 = listener.marker_at
        need = RECOVERY_CYCLES + STEADY_CYCLES
        listener.wait_for(lambda s: len(s.ctrl) >= c0 + need and len(s.plant) >= p0 + need,
                          f"{need} cycles after the fuzz")
        with listener._cond:
            ctrl_after, plant_after = listener.ctrl[c0:c0 + need], listener.plant[p0:p0 + need]
        assert controller.poll() is None and plant.poll() is None
        _stop(plant)
        _stop(controller)
        listener.close()
        listener = None
        _stop(broker)
    finally:
        if listener is not None:
            listener.close()
        for p in reversed(started):
            _stop(p)
        for f in logs.values():
            f.close()

    # --- both services lived through it
    for name, proc in (("controller", controller), ("plant", plant)):
        err = stderr_of(name)
        assert proc.returncode == 0, f"{name} exit {proc.returncode}: {err[-3000:]}"
        assert "Traceback" not in err and "internal error" not in err, f"{name}: {err[-3000:]}"
    ctrl_sum = json.loads((ctrl_out / "controller_summary.json").read_text())
    plant_sum = json.loads((plant_out / "plant_summary.json").read_text())

    # --- what the fuzzer sent: every ID, every DLC in every class, every verdict per message, at the rate asked
    assert sent["seed"] == SEED
    assert sent["sent"] == sum(c["frames"] for c in sent["classes"].values())
    if DURATION_S is None:
        assert FRAMES <= sent["sent"] - 1 < FRAMES + 8   # whole bursts of 8, then the marker
    assert sent["dlcs_covered"] == list(range(9))
    if DURATION_S is None or DURATION_S >= 6:   # the sweep takes 0x800 / (0.25 * rate) seconds
        assert sent["ids_covered"] == 0x800
        for cls, per_dlc in sent["dlc_by_class"].items():
            assert all(n > 0 for n in per_dlc), (cls, per_dlc)
        for name, m in sent["messages"].items():
            assert m["wrong_dlc"] > 0 and m["bad_crc"] > 0 and m["crc_ok"] > 0, (name, m)
    assert sent["rate_hz"] >= 0.5 * RATE_HZ, sent["rate_hz"]

    # --- the loop came back
    c_rec, p_rec = _recovery(ctrl_after, CtrlMode.NORMAL), _recovery(plant_after, PlantMode.RUNNING)
    assert c_rec is not None and c_rec <= RECOVERY_CYCLES, ("CtrlMode after the fuzz", ctrl_after[:40])
    assert p_rec is not None and p_rec <= RECOVERY_CYCLES, ("PlantMode after the fuzz", plant_after[:40])

    # --- the broker's per-reader drops, the reader recognised by the frames it sent
    left = [(int(n_in), int(dropped)) for _, n_in, dropped in LEFT.findall(stderr_of("broker"))]
    by_in = {}
    for n_in, dropped in left:
        by_in.setdefault(n_in, []).append(dropped)
    ctrl_stats, plant_stats = ctrl_sum["stats"], plant_sum["stats"]
    for who, n in (("controller", ctrl_stats["frames_sent"]), ("plant", plant_stats["frames_sent"]),
                   ("fuzzer", sent["sent"])):
        assert len(by_in.get(n, [])) == 1, (who, n, left)
    d_ctrl, d_plant = by_in[ctrl_stats["frames_sent"]][0], by_in[plant_stats["frames_sent"]][0]

    # --- every rejection counted
    fz = sent["classes"]
    ctrl_rx, plant_rx = ctrl_sum["rx"], plant_sum["rx"]
    ctrl_watched = [s.name for s in codec.sent_by("PLANT")]
    plant_watched = [s.name for s in codec.sent_by("CONTROLLER")]
    ctrl_tot = _check_monitor("controller", ctrl_rx, sent, ctrl_watched, d_ctrl)
    plant_tot = _check_monitor("plant", plant_rx, sent, plant_watched, d_plant)
    assert ctrl_tot["fuzz_frames"] == fz["ctrl_read"]["frames"]
    assert plant_tot["fuzz_frames"] == fz["plant_read"]["frames"]
    unknown = fz["unknown"]["frames"]
    assert unknown - d_ctrl <= ctrl_rx["unknown_id"] <= unknown, (ctrl_rx["unknown_id"], unknown, d_ctrl)
    assert unknown - d_plant <= plant_rx["unknown_id"] <= unknown, (plant_rx["unknown_id"], unknown, d_plant)
    e_ctrl = fz["plant_read"]["frames"] + sent["xcp_frames"]["XCP_RES"]
    assert e_ctrl - d_ctrl <= ctrl_rx["unwatched"] <= e_ctrl, (ctrl_rx["unwatched"], e_ctrl)
    xcp_answers = ctrl_stats["frames_sent"] - 4 * ctrl_stats["cycles"]
    e_plant = fz["ctrl_read"]["frames"] + fz["xcp"]["frames"] + xcp_answers
    assert e_plant - d_plant <= plant_rx["unwatched"] <= e_plant, (plant_rx["unwatched"], e_plant)
    # the genuine traffic kept flowing: the controller answered every plant cycle but a few
    assert ctrl_rx["messages"]["PLANT_STATUS"]["good"] >= 0.9 * plant_stats["cycles"]

    report = {
        "seconds": sent["seconds"], "rate_hz": sent["rate_hz"], "sent": sent["sent"],
        "sent_per_class": {k: v["frames"] for k, v in fz.items()},
        "crc_ok": {k: {x: fz[k][x] for x in ("crc_ok_chance", "crc_ok_chance_counter_ok", "crc_ok_crafted",
                                                 "crc_ok_counter_ok")}
                   for k in ("ctrl_read", "plant_read")},
        "controller": {"rejected": ctrl_tot["rejected"], "errors": ctrl_rx["errors"],
                       "unknown_id": ctrl_rx["unknown_id"], "unwatched": ctrl_rx["unwatched"], "drops": d_ctrl},
        "plant": {"rejected": plant_tot["rejected"], "errors": plant_rx["errors"],
                  "unknown_id": plant_rx["unknown_id"], "unwatched": plant_rx["unwatched"], "drops": d_plant},
        "xcp_answers": xcp_answers, "recovery_cycles": {"controller": c_rec, "plant": p_rec},
        "deadline_cycles": ctrl_stats["deadline_cycles"], "degraded_cycles": ctrl_sum["degraded_cycles"],
    }
    print("bus fuzz: " + json.dumps(report))
    with contextlib.suppress(OSError):
        Path(os.environ.get("HIL_BUS_FUZZ_REPORT", os.devnull)).write_text(json.dumps(report, indent=1))
