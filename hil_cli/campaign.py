"""`hil campaign`: every fault against the live stack, in lockstep and in real time, measured from the bus.

Each fault gets a fresh stack of its own: a private local bus (its own channel), the controller, the plant (HDLC at
60 km/h for a fixed number of cycles), a bus-only recorder (`hil record --no-telemetry`) and a bus observer; a bus
fault adds a fault proxy (`hil inject`) in front of the service that receives the faulted frames, a process fault
kills and restarts a service or the broker, a file fault starts a command on a malformed file. Then, per fault:

- detection latency: cycles from the fault's onset until the receiver flags it (CTRL_STATUS FaultFlags
  INPUT_E2E_INVALID / INPUT_TIMEOUT / INPUTS_HELD or DEGRADED; PLANT_STATUS COMMAND_HELD / COMMAND_E2E_INVALID /
  COMMAND_TIMEOUT or SAFE), the onset cycle counting as 1;
- time to the safe state (controller DEGRADED, plant SAFE), from the start of the first run of three consecutive
  faulty cycles (a shorter fault is bridged by design and needs no safe state);
- recovery: cycles after the fault cleared until the receiver is back to normal for good;
- frames lost outside the fault window (both services' contract frames on the main bus, and what reached the
  receiver behind the proxy), the fault window plus its clearing cycle excluded;
- whether the recording stayed valid (the MCAP reads to its footer), the other services kept running, and no
  traceback reached any output.

A restart of the bus itself (the local broker, the hub) leaves nothing on the bus to measure during the outage, so
those two are judged on the services' own per-cycle records: the controller's `--timing-out` record (cycle, mode,
flags) and the plant's `--out` log (safe state, command held); the frames lost are still counted on the bus. The
faults of the services around the loop (recorder disk full, a Zenoh peer restarted, malformed calibration requests)
are in `hil_cli.campaign_services`.

The specified behaviour (issue 14): detection within 2 cycles, safe state within 3, recovery within 10 after the fault
clears, nothing lost outside the fault window, the other services keep running, every service reconnects to a
restarted broker by itself, no traceback. Unknown IDs and babble must cause no reaction at all (no false alarm).
File faults must end with a clear message and exit code 2, without a traceback.

Writes DIR/campaign.md, DIR/campaign.json and DIR/<fault>-<mode>.png (timeline).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from hil import argtypes, proc

DETECT_WITHIN = 2
SAFE_WITHIN = 3
RECOVER_WITHIN = 10
ONSET, CLEAR = 100, 150          # bus fault window, plant cycles
CYCLES = 260                     # plant cycles of a bus-fault run
PROCESS_CYCLES = 450             # plant cycles of a process-fault run (a restart takes 1-2 s)
KILL_AT = 100
_RUNS = iter(range(10**9))


@dataclass(frozen=True)
class Case:
    name: str
    kind: str                                  # bus | process | file
    what: str                                  # one line for the table
    specs: tuple[str, ...] = ()                # bus: hil inject specs
    receiver: str = "controller"               # bus: the service behind the proxy
    sides: tuple[str, ...] = ("controller",)   # who must react ("" for none: no false alarm allowed)
    modes: tuple[str, ...] = ("lockstep", "realtime")
    argv: tuple[str, ...] = ()                 # file: the command (after `python -m`)
    window: tuple[int, int] = (ONSET, CLEAR)
    backend: str = "local"                     # the bus: the local bus, or the loopback hub (python-can-remote)


def _w(spec: str, window=(ONSET, CLEAR)) -> str:
    return f"{spec}@{window[0]}c-{window[1]}c"


BUS_CASES = [
    Case("drop-50pct", "bus", "VEH_MOTION_1: 50 % of frames lost", (_w("drop:VEH_MOTION_1:50%"),)),
    Case("drop-all", "bus", "STEER_FB: every frame lost", (_w("drop:STEER_FB:100%"),)),
    Case("delay-50ms", "bus", "VEH_MOTION_1 delayed 50 ms", (_w("delay:VEH_MOTION_1:50ms"),)),
    Case("crc", "bus", "VEH_MOTION_2: wrong CRC", (_w("crc:VEH_MOTION_2"),)),
    Case("counter-freeze", "bus", "WHEEL_SPEEDS: alive counter frozen", (_w("freeze:WHEEL_SPEEDS"),)),
    Case("counter-skip", "bus", "DRIVER_INPUT: alive counter +2 per frame", (_w("skip:DRIVER_INPUT:2"),)),
    Case("wrong-dlc", "bus", "TORQUE_FB: DLC 7", (_w("dlc:TORQUE_FB:7"),)),
    Case("value-nan", "bus", "VehSpeed = NaN pattern (0x8000), valid E2E", (_w("value:VEH_MOTION_1.VehSpeed:nan"),)),
    Case("value-inf", "bus", "YawRate = +Inf pattern (field max), valid E2E", (_w("value:VEH_MOTION_2.YawRate:inf"),)),
    Case("value-neg-inf", "bus", "LatAccel = -Inf pattern (field min), valid E2E",
         (_w("value:VEH_MOTION_1.LatAccel:-inf"),)),
    Case("value-out-of-range", "bus", "SteerWheelAngle one step past its DBC range",
         (_w("value:DRIVER_INPUT.SteerWheelAngle:oor"),)),
    # Lockstep: the controller's only clock is the plant's frames; without them no time passes for it.
    Case("sensor-silence", "bus", "every plant frame lost", (_w("silence:sensors"),), modes=("realtime",)),
    Case("unknown-ids", "bus", "IDs 0x555, 0x6A0 at 1 kHz (not in the DBC)", (_w("unknown:0x555,0x6A0:1000hz"),),
         sides=()),
    Case("babble", "bus", "babbling node at 0x000, 5 kHz", (_w("babble:5000hz"),), sides=()),
    Case("command-crc", "bus", "TORQUE_CMD: wrong CRC", (_w("crc:TORQUE_CMD"),), receiver="plant", sides=("plant",)),
    Case("command-drop", "bus", "STEER_CMD: every frame lost", (_w("drop:STEER_CMD:100%"),), receiver="plant",
         sides=("plant",)),
    Case("command-value-oor", "bus", "TrqCmd_FL one step past its DBC range, valid E2E",
         (_w("value:TORQUE_CMD.TrqCmd_FL:oor"),), receiver="plant", sides=("plant",)),
    # Without CTRL_STATUS a lockstep plant waits its 1 s reply timeout per cycle: a short window.
    Case("command-silence", "bus", "every controller frame lost (6 cycles)", (_w("silence:commands", (100, 106)),),
         receiver="plant", sides=("plant",), window=(100, 106)),
]
PROCESS_CASES = [
    Case("kill-controller", "process", "controller SIGKILLed, restarted", sides=("plant",)),
    Case("kill-plant", "process", "plant SIGKILLed, restarted", sides=("controller",), modes=("realtime",)),
    # Lockstep: without the broker no plant frame arrives, and no time passes for the controller (as for the plant).
    Case("restart-broker", "process", "local bus broker SIGKILLed, restarted", sides=("controller", "plant"),
         modes=("realtime",)),
    Case("restart-hub", "process", "loopback hub (python-can-remote) SIGKILLed, restarted",
         sides=("controller", "plant"), modes=("realtime",), backend="hub"),
]
RESTARTS = ("restart-broker", "restart-hub")   # the bus itself goes away: nothing can be seen on it meanwhile
# The services around the loop (hil_cli.campaign_services): none of these may touch the loop.
SERVICE_CASES = [
    Case("recorder-disk-full", "service", "the recorder's file system fills up (a 64 kB tmpfs)", sides=()),
    # Telemetry re-linking is a matter of wall-clock time; a lockstep run is over before a new peer is up.
    Case("restart-zenoh-peer", "service", "the recorder, a Zenoh peer with telemetry, SIGKILLed and restarted",
         sides=(), modes=("realtime",)),
    Case("calibration-malformed", "service", "malformed calibration requests on the live plane (not MessagePack, "
         "wrong types, unknown names, NaN, out of range, 3 MB, paths outside)", sides=()),
]


def _file_cases() -> list[Case]:
    return [
        Case("bad-params-json", "file", "--params-file: not JSON", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_json}", "--cycles", "1")),
        Case("bad-params-types", "file", "--params-file: a string where a number goes", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_types}", "--cycles", "1")),
        Case("bad-params-unknown", "file", "--params-file: unknown parameter names", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_unknown}", "--cycles", "1")),
        Case("bad-params-huge", "file", "--params-file: 20 MB of parameters", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_huge}", "--cycles", "1")),
        Case("bad-zenoh-config", "file", "--zenoh-config: not JSON5", modes=("startup",),
             argv=("controller_svc", "--telemetry", "--zenoh-config", "{bad_json}", "--cycles", "1")),
        Case("bad-dbc", "file", "HIL_DBC: a malformed DBC", modes=("startup",),
             argv=("controller_svc", "--cycles", "1")),
        Case("bad-mcap-replay", "file", "hil replay --to controller on a truncated MCAP", modes=("startup",),
             argv=("hil_cli", "replay", "{bad_mcap}", "--to", "controller")),
        Case("bad-mcap-info", "file", "hil mcap info on garbage", modes=("startup",),
             argv=("hil_cli", "mcap", "info", "{garbage}")),
    ]


ALL_CASES = BUS_CASES + PROCESS_CASES + SERVICE_CASES + _file_cases()
NAMES = [c.name for c in ALL_CASES]


# ------------------------------------------------------------------------------------------------- processes
class Service:
    """A child process (`python -m hil.proc MODULE ...`, so it dies with us) whose stdout lines are collected."""

    def __init__(self, name: str, argv: list[str], workdir: Path, env: dict | None = None):
        self.name = name
        self.argv = argv
        self.stderr_path = workdir / f"{name}.{next(_RUNS)}.stderr"
        self._stderr = open(self.stderr_path, "w+")  # noqa: SIM115 (closed in stop)
        self.proc = proc.spawn(argv, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                               env=env, start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_line(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                if line.startswith(prefix):
                    return line
            if self.proc.poll() is not None:
                self._reader.join(2)
                if any(line.startswith(prefix) for line in self.lines):
                    continue
                raise RuntimeError(f"{self.name} exited ({self.proc.returncode}) before {prefix!r}: "
                                   f"{self.stderr()[-800:]}")
            time.sleep(0.01)
        raise RuntimeError(f"{self.name} printed no {prefix!r} within {timeout_s:.0f} s: {self.stderr()[-800:]}")

    def stderr(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(5)
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        self._stderr.close()
        return self.proc.returncode


class Observer:
    """A bus node that records every frame (receipt time, ID, data), reconnecting across broker restarts."""

    def __init__(self, bus, status_id: int):
        self.bus = bus
        self.frames: list[tuple[int, int, bytes]] = []
        self.status_id = status_id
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
            self.frames.append((time.monotonic_ns(), msg.arbitration_id, data))
            if msg.arbitration_id == self.status_id and len(data) == 8:
                self.last_counter = (int.from_bytes(data, "little") >> 23) & 0xFFFF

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


# ---------------------------------------------------------------------------------------------------- results
@dataclass
class Result:
    name: str
    mode: str
    what: str
    kind: str
    onset: int | None = None
    clear: int | None = None
    sustained: bool = False
    detect: int | None = None
    safe: int | None = None
    recover: int | None = None
    lost_outside: int | None = None
    false_alarms: int = 0
    recording_valid: bool | None = None
    services_kept_running: bool | None = None
    traceback: bool = False
    exit_code: int | None = None
    message: str = ""
    sides: dict = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    error: str = ""
    wall_s: float = 0.0

    @property
    def verdict(self) -> str:
        return "met" if not self.failures and not self.error else "NOT met"


def _judge(res: Result, case: Case) -> None:
    f = res.failures
    if res.traceback:
        f.append("a traceback reached an output")
    if case.kind == "file":
        if res.exit_code != 2:
            f.append(f"exit code {res.exit_code}, not 2")
        if not res.message:
            f.append("no message on stderr")
        return
    for side in case.sides:
        s = res.sides.get(side, {})
        must_detect = res.sustained or case.kind != "process" or s.get("detect") is not None
        if must_detect and (s.get("detect") is None or s["detect"] > DETECT_WITHIN):
            f.append(f"{side}: detection {s.get('detect')} > {DETECT_WITHIN} cycles")
        if res.sustained and (s.get("safe") is None or s["safe"] > SAFE_WITHIN):
            f.append(f"{side}: safe state {s.get('safe')} > {SAFE_WITHIN} cycles")
        if s.get("recover") is None or s["recover"] > RECOVER_WITHIN:
            f.append(f"{side}: recovery {s.get('recover')} > {RECOVER_WITHIN} cycles")
    # Real time on a shared VM has reactions of its own (a stall: held cycles, a late plant): reported, not judged.
    if not case.sides and res.false_alarms and res.mode == "lockstep":
        f.append(f"{res.false_alarms} cycles reacted to a fault that needs no reaction")
    elif res.false_alarms and res.mode == "lockstep":
        f.append(f"{res.false_alarms} cycles reacted outside the fault")
    if res.lost_outside:
        f.append(f"{res.lost_outside} frames lost outside the fault window")
    if res.recording_valid is False:
        f.append("the recording is not valid")
    if res.services_kept_running is False:
        f.append("a service stopped")


# ------------------------------------------------------------------------------------------------------- runs
class Stack:
    """One fault run's processes, started and stopped here (by PID, even on failure)."""

    def __init__(self, workdir: Path, mode: str, *, rt: bool, backend: str = "local"):
        self.backend = backend
        self.workdir = workdir
        self.mode = mode
        self.lockstep = mode == "lockstep"
        self.rt = rt
        tag = f"fc{os.getpid()}x{next(_RUNS)}"
        self.main, self.svc = tag, f"{tag}s"
        self.brokers: dict[str, object] = {}
        self.services: dict[str, Service] = {}
        self.observers: list[Observer] = []
        self.hub_ports: dict[str, int] = {}

    def broker(self, channel: str) -> None:
        from hil.bus import HubProcess, LocalBrokerProcess

        if self.backend == "hub":
            self.brokers[channel] = HubProcess("127.0.0.1", self._hub_port(channel))
        else:
            self.brokers[channel] = LocalBrokerProcess(channel)

    def _hub_port(self, channel: str) -> int:
        return self.hub_ports.setdefault(channel, _free_tcp_port())

    def bus_args(self, channel: str) -> list[str]:
        if self.backend == "hub":
            return ["--bus", "hub", "--hub-port", str(self._hub_port(channel)), "--no-autostart-hub"]
        return ["--bus", "local", "--channel", channel, "--no-autostart-hub"]

    def observer(self, channel: str, status_id: int) -> Observer:
        """A bus node on `channel` that records every frame and outlives a restart of the broker or hub."""
        if self.backend == "hub":
            from hil.hub import hub_url
            from hil.hubclient import HubBus

            bus = HubBus(hub_url("127.0.0.1", self._hub_port(channel)), reconnect_s=60.0)
        else:
            from hil.localbus import LocalBus

            bus = LocalBus(channel, reconnect_s=60.0)
        obs = Observer(bus, status_id)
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

    def start(self, name: str, argv: list[str], ready: str | None = "READY", timeout_s: float = 60.0) -> Service:
        s = Service(name, argv, self.workdir)
        self.services[name] = s
        if ready:
            s.wait_line(ready, timeout_s)
        return s

    def start_loop(self, recorder_argv: list[str], controller_argv: list[str], plant_argv: list[str]):
        """The main bus with an observer, the recorder and the controller (both ready), then the plant; returns
        (observer, controller, plant) once the plant has reached the fault's cycle KILL_AT."""
        self.broker(self.main)
        obs = self.observer(self.main, self._status_id())
        self.start("recorder", recorder_argv, ready=None)
        ctrl = self.start("controller", controller_argv, ready=None)
        self.services["recorder"].wait_line("READY", 60)
        ctrl.wait_line("READY", 60)
        plant = self.start("plant", plant_argv, ready=None)
        if not obs.wait_cycle(KILL_AT, 120):
            raise RuntimeError("the plant did not reach the fault's cycle")
        return obs, ctrl, plant

    @staticmethod
    def _status_id() -> int:
        from hil.contract import load_codec

        return load_codec().spec("PLANT_STATUS").frame_id

    def close(self) -> None:
        for obs in self.observers:
            obs.close()
        for s in reversed(list(self.services.values())):
            s.stop()
        for b in self.brokers.values():
            b.close()


def _own_timeline(directory: Path):
    """The services' own per-cycle view (what each decided, whether or not the bus carried it): the controller's
    timing record (`--timing-out`: cycle, mode, flags; compute start as the cycle's time) and the plant's log
    (`--out`: safe and command_held; row k, sampled at the start of cycle k, describes interval k - 1)."""
    import numpy as np

    from hil.core.types import PlantFlags, PlantMode
    from hil.timing import load_timing
    from hil_cli.fault_analysis import Timeline

    try:
        ctrl = load_timing(directory, "controller")
        with np.load(directory / "plant_log.npz") as data:
            plant = {k: data[k] for k in ("t_s", "safe", "command_held")}
    except (OSError, KeyError, ValueError):
        return None
    tl = Timeline()
    last = round(float(plant["t_s"][-1]) / 0.01) if len(plant["t_s"]) else -1
    for c, mode, flags, t in zip(ctrl["cycle"], ctrl["mode"], ctrl["flags"], ctrl["start_ns"], strict=True):
        if c <= last:   # after the plant's last cycle the controller's deadline timer runs on: not the run
            tl.ctrl[int(c)] = (int(mode), int(flags))
            tl.status_t_ns[int(c)] = int(t)
    for t_s, safe, held in zip(plant["t_s"], plant["safe"], plant["command_held"], strict=True):
        k = round(float(t_s) / 0.01)
        flags = (PlantFlags.COMMAND_TIMEOUT if safe else 0) | (PlantFlags.COMMAND_HELD if held else 0)
        tl.plant[k - 1] = (int(PlantMode.SAFE if safe else PlantMode.RUNNING), int(flags))
    return tl if tl.ctrl and tl.plant else None


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _recording_valid(directory: Path) -> bool | None:
    from hil.recording.reader import RecordingReadError, scan

    files = sorted(directory.glob("*.mcap"))
    if not files:
        return False
    try:
        return all((r := scan(f)).finished and not r.truncated and r.messages > 0 for f in files)
    except (RecordingReadError, OSError, ValueError):
        return False


def _tracebacks(services) -> bool:
    return any("Traceback" in s.stderr() or any("Traceback" in line for line in s.lines) for s in services)


def run_bus_case(case: Case, mode: str, workdir: Path, *, rt: bool, seed: int = 0) -> tuple[Result, dict]:
    from hil.contract import load_codec
    from hil_cli import fault_analysis as fa

    codec = load_codec()
    res = Result(case.name, mode, case.what, case.kind)
    st = Stack(workdir, mode, rt=rt)
    log_path = workdir / f"{case.name}-{mode}.faults.jsonl"
    rec_dir = workdir / f"{case.name}-{mode}-rec"
    status_id = codec.spec("PLANT_STATUS").frame_id
    try:
        st.broker(st.main)
        st.broker(st.svc)
        main_obs = st.observer(st.main, status_id)
        svc_obs = st.observer(st.svc, status_id)
        ctrl_ch = st.svc if case.receiver == "controller" else st.main
        plant_ch = st.svc if case.receiver == "plant" else st.main
        faults = [a for spec in case.specs for a in ("--fault", spec)]
        st.start("proxy", ["hil_cli", "inject", *faults, "--service-channel", st.svc, "--seed", str(seed),
                           "--log", str(log_path), *st.bus_args(st.main), *(["--lockstep"] if st.lockstep else [])],
                 ready=None)
        st.start("recorder", ["hil_cli", "record", "--no-telemetry", "--out", str(rec_dir), "--flush-interval",
                              "0.2", *st.bus_args(st.main)], ready=None)
        st.start("controller", st.controller_argv(ctrl_ch), ready=None)
        for name in ("proxy", "recorder", "controller"):
            st.services[name].wait_line("READY", 60)
        plant = st.start("plant", st.plant_argv(plant_ch, CYCLES), ready=None)
        plant.proc.wait(CYCLES * (1.2 if st.lockstep else 0.05) + 120)
        time.sleep(0.1)   # the last answers reach the observers
        others = [st.services[n] for n in ("proxy", "recorder", "controller")]
        res.services_kept_running = all(s.alive for s in others) and plant.proc.returncode == 0
        if plant.proc.returncode != 0:
            res.error = f"plant exited {plant.proc.returncode}: {plant.stderr()[-500:]}"
    except RuntimeError as exc:
        res.error = str(exc)
    finally:
        services = list(st.services.values())
        st.close()
    res.traceback = _tracebacks(services)
    res.recording_valid = _recording_valid(rec_dir) if rec_dir.exists() else False
    actions = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
    main_tl = fa.build_timeline(main_obs.frames, codec, lockstep=st.lockstep)
    recv_tl = fa.build_timeline(svc_obs.frames, codec, lockstep=st.lockstep)
    affected = sorted({a["cycle"] for a in actions})
    if case.sides and not affected and not res.error:
        res.error = "the fault altered no frame"
    onset = affected[0] if affected else case.window[0]
    clear = affected[-1] + 1 if affected else case.window[1]
    res.onset, res.clear = onset, clear
    res.sustained = fa.sustained_start(affected) is not None
    for side in ("controller", "plant"):
        s = fa.measure_side(main_tl, side, onset, clear, affected, stable=20 if st.lockstep else 10)
        res.sides[side] = fa.as_dict(s)
    _summarise(res, case)
    exclude = (onset, clear + 1)
    lost = fa.lost_frames(main_tl, codec, exclude=exclude)
    lost += fa.lost_frames(recv_tl, codec, exclude=exclude, plant=case.receiver == "controller",
                           ctrl=case.receiver == "plant")
    res.lost_outside = lost
    _judge(res, case)
    return res, {"main": main_tl, "actions": actions}


def _summarise(res: Result, case: Case) -> None:
    sides = case.sides or ("controller", "plant")
    vals = [res.sides[s] for s in sides]

    def worst(key):
        xs = [v[key] for v in vals]
        return None if any(x is None for x in xs) else max(xs)

    res.detect = worst("detect") if case.sides else None
    res.safe = worst("safe") if res.sustained and case.sides else None
    res.recover = worst("recover")
    res.false_alarms = sum(v["false_alarms"] for v in vals) if case.sides else sum(
        1 for s in ("controller", "plant") if res.sides[s]["detect"] is not None)


def run_process_case(case: Case, mode: str, workdir: Path, *, rt: bool) -> tuple[Result, dict]:
    from hil.contract import load_codec
    from hil_cli import fault_analysis as fa

    codec = load_codec()
    res = Result(case.name, mode, case.what, case.kind)
    st = Stack(workdir, mode, rt=rt, backend=case.backend)
    rec_dir = workdir / f"{case.name}-{mode}-rec"
    own_dir = workdir / f"{case.name}-{mode}-own"
    t_kill = t_clear = None
    kept = True
    try:
        own = case.name in RESTARTS   # the services' own records of the outage (nothing is on the bus)
        obs, ctrl, plant = st.start_loop(
            ["hil_cli", "record", "--no-telemetry", "--out", str(rec_dir), "--flush-interval", "0.2",
             *st.bus_args(st.main)],
            [*st.controller_argv(st.main), *(["--timing-out", str(own_dir)] if own else [])],
            [*st.plant_argv(st.main, PROCESS_CYCLES), *(["--out", str(own_dir)] if own else [])])
        t_kill = time.monotonic_ns()
        if case.name == "kill-controller":
            ctrl.kill()
            st.services["controller-old"] = st.services.pop("controller")
            ctrl = st.start("controller", st.controller_argv(st.main))
            t_clear = time.monotonic_ns()
        elif case.name == "kill-plant":
            plant.kill()
            st.services["plant-old"] = st.services.pop("plant")
            t_spawn = time.monotonic_ns()
            plant = st.start("plant", st.plant_argv(st.main, PROCESS_CYCLES - KILL_AT), ready=None)
            t_clear = t_spawn   # refined below: the new plant's first PLANT_STATUS
        elif case.name in RESTARTS:
            broker = st.brokers.pop(st.main)
            broker.proc.kill()
            broker.proc.wait(10)
            broker.close()
            st.broker(st.main)
            t_clear = time.monotonic_ns()
        plant.proc.wait(PROCESS_CYCLES * (1.2 if st.lockstep else 0.05) + 120)
        time.sleep(0.1)
        kept = ctrl.alive and st.services["recorder"].alive and plant.proc.returncode == 0
        if plant.proc.returncode != 0:
            res.error = f"plant exited {plant.proc.returncode}: {plant.stderr()[-500:]}"
    except RuntimeError as exc:
        res.error = str(exc)
    finally:
        services = list(st.services.values())
        st.close()
    res.services_kept_running = kept
    res.traceback = _tracebacks([s for s in services if not s.name.endswith("-old")])
    res.recording_valid = _recording_valid(rec_dir) if rec_dir.exists() else False
    tl = fa.build_timeline(obs.frames, codec, lockstep=st.lockstep)
    own_tl = None
    if t_kill is not None and t_clear is not None:
        onset = kill_cycle = tl.cycle_at(t_kill)
        if case.name == "kill-plant":
            new = [c for c, t in tl.status_t_ns.items() if t >= t_clear]
            clear = min(new) if new else None
        else:
            clear = tl.cycle_at(t_clear)
        if case.name in RESTARTS and onset is not None:
            # Without the broker the bus carries nothing, so the reaction inside the outage cannot be seen on it;
            # it is judged on the services' own per-cycle records (_own_timeline), the frames lost on the bus.
            own_tl = _own_timeline(own_dir)
            if own_tl is None:
                res.error = res.error or "the services' own records of the outage are missing"
            else:
                o_kill, o_clear = own_tl.cycle_at(t_kill), own_tl.cycle_at(t_clear)
                o_onset, o_clear = o_kill + 1, max(o_clear, o_kill + 1)
                res.onset, res.clear = o_onset, o_clear
                affected = list(range(o_onset, o_clear))
                res.sustained = fa.sustained_start(affected) is not None
                for side in ("controller", "plant"):
                    res.sides[side] = fa.as_dict(fa.measure_side(own_tl, side, o_onset, o_clear, affected,
                                                                 stable=10))
                _summarise(res, case)
                seen = sorted(tl.status_t_ns)
                back = [c for p, c in itertools.pairwise(seen) if c - p > 3 and tl.status_t_ns[c] >= t_kill]
                bus_back = back[0] if back else clear
                res.lost_outside = fa.lost_frames(tl, codec, exclude=(kill_cycle, bus_back + 1))
        elif onset is not None and clear is not None:
            onset += 1   # the cycle running at the kill still got (most of) its frames
            clear = max(clear, onset)
            unanswered = {c for c in tl.status_t_ns if c >= kill_cycle and c not in tl.ctrl}
            if st.lockstep and unanswered:
                # A lockstep plant waits for each answer (its reply timeout; no simulated time passes), so the
                # outage is the cycles it ran without one, as seen on the bus, not the wall-clock window, which
                # the plant runs through at full speed once the new controller answers.
                onset = clear = min(unanswered)
                while clear in unanswered:
                    clear += 1
            res.onset, res.clear = onset, clear
            affected = list(range(onset, clear))
            res.sustained = fa.sustained_start(affected) is not None
            for side in ("controller", "plant"):
                res.sides[side] = fa.as_dict(fa.measure_side(tl, side, onset, clear, affected,
                                                             stable=20 if st.lockstep else 10))
            _summarise(res, case)
            res.lost_outside = fa.lost_frames(tl, codec, exclude=(min(onset, kill_cycle + 1) - 1, clear + 1))
        else:
            res.error = res.error or "the fault's cycles could not be placed on the bus"
    _judge(res, case)
    return res, {"main": own_tl if own_tl is not None else tl, "actions": []}


def _make_bad_files(d: Path) -> dict[str, str]:
    files = {
        "bad_json": d / "bad.json", "bad_types": d / "bad_types.json", "bad_unknown": d / "bad_unknown.json",
        "bad_huge": d / "bad_huge.json", "bad_mcap": d / "bad.mcap", "garbage": d / "garbage.mcap",
        "bad_dbc": d / "bad.dbc",
    }
    files["bad_json"].write_text("{ this is not json")
    from controller_svc.params.store import FILE_FORMAT

    files["bad_types"].write_text(json.dumps({"format": FILE_FORMAT,
                                              "parameters": {"smc.reaching_gain_lambda_1ps": "fast"}}))
    files["bad_unknown"].write_text(json.dumps({"format": FILE_FORMAT, "parameters": {"no.such_parameter": 1.0}}))
    with open(files["bad_huge"], "w") as f:
        f.write(json.dumps({"format": FILE_FORMAT})[:-1] + ', "parameters": {')
        f.write(",".join(f'"p{i}.x": {i}' for i in range(1_500_000)))
        f.write("}}")
    golden = Path(__file__).resolve().parents[1] / "tests" / "data" / "golden_session.mcap"
    if golden.exists():
        files["bad_mcap"].write_bytes(golden.read_bytes()[:40_000])
    else:
        files["bad_mcap"].write_bytes(b"\x89MCAP0\r\n" + os.urandom(4000))
    files["garbage"].write_bytes(os.urandom(5000))
    files["bad_dbc"].write_text('VERSION ""\n\nBO_ 256 STEER_CMD: 8 CONTROLLER\n SG_ broken : 0|8@1+ (1,0) [0|\n')
    return {k: str(v) for k, v in files.items()}


def run_file_case(case: Case, workdir: Path) -> tuple[Result, dict]:
    res = Result(case.name, "startup", case.what, case.kind)
    d = workdir / "files"
    d.mkdir(exist_ok=True)
    files = _make_bad_files(d)
    argv = [a.format(**files) for a in case.argv]
    env = dict(os.environ)
    if case.name == "bad-dbc":
        env["HIL_DBC"] = files["bad_dbc"]
    tag = f"fc{os.getpid()}x{next(_RUNS)}"
    if argv[0] == "controller_svc":
        argv += ["--bus", "virtual", "--channel", tag]
    try:
        p = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=120, env=env,
                           stdin=subprocess.DEVNULL)
        res.exit_code = p.returncode
        res.traceback = "Traceback" in p.stderr or "Traceback" in p.stdout
        res.message = p.stderr.strip().splitlines()[-1][:300] if p.stderr.strip() else ""
    except subprocess.TimeoutExpired:
        res.error = "did not end within 120 s"
    _judge(res, case)
    return res, {}


# ------------------------------------------------------------------------------------------------------ report
def _fmt(x) -> str:
    return "–" if x is None else str(x)


def write_report(results: list[Result], out: Path, extras: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    doc = {"spec": {"detect_within_cycles": DETECT_WITHIN, "safe_within_cycles": SAFE_WITHIN,
                    "recover_within_cycles": RECOVER_WITHIN},
           "results": [{**asdict(r), "verdict": r.verdict} for r in results]}
    (out / "campaign.json").write_text(json.dumps(doc, indent=1))
    lines = ["# Fault campaign", "",
             f"Specified: detection within {DETECT_WITHIN} cycles, safe state within {SAFE_WITHIN} (when the fault "
             f"lasts 3 cycles or more), recovery within {RECOVER_WITHIN} after it clears, nothing lost outside the "
             "fault window, the other services keep running, the recording stays valid, no traceback. Cycles are "
             "10 ms plant cycles; detection and safe state count the onset cycle as 1, recovery counts the cycles "
             "after the fault cleared.", "",
             "| fault | mode | what | window | detect | safe | recover | lost outside | recording | verdict |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        if r.kind == "file":
            lines.append(f"| {r.name} | {r.mode} | {r.what} | – | exit {r.exit_code} | – | – | – | – | "
                         f"{r.verdict} |")
            continue
        window = "–" if r.onset is None else f"{r.onset}–{r.clear}"
        rec = "valid" if r.recording_valid else "INVALID"
        lines.append(f"| {r.name} | {r.mode} | {r.what} | {window} | {_fmt(r.detect)} | "
                     f"{_fmt(r.safe) if r.sustained else 'n/a'} | {_fmt(r.recover)} | {_fmt(r.lost_outside)} | "
                     f"{rec} | {r.verdict} |")
    failed = [r for r in results if r.verdict != "met"]
    lines += ["", f"{len(results) - len(failed)} of {len(results)} met."]
    if failed:
        lines += ["", "## Not met", ""]
        lines += [f"- **{r.name}** ({r.mode}): {'; '.join(r.failures) or r.error}" for r in failed]
    files = [r for r in results if r.kind == "file"]
    if files:
        lines += ["", "## Start-up messages", ""]
        lines += [f"- {r.name}: exit {r.exit_code}: `{r.message}`" for r in files]
    (out / "campaign.md").write_text("\n".join(lines) + "\n")
    for r in results:
        if r.kind != "file" and (r.name, r.mode) in extras:
            _timeline_png(r, extras[(r.name, r.mode)], out / f"{r.name}-{r.mode}.png")


def _timeline_png(r: Result, extra: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tl = extra["main"]
    fig, axes = plt.subplots(2, 1, figsize=(9, 4.2), sharex=True)
    for ax, table, label, names in ((axes[0], tl.ctrl, "controller", ("INIT", "NORMAL", "DEGRADED", "FAULT")),
                                    (axes[1], tl.plant, "plant", ("IDLE", "RUNNING", "SAFE", "FINISHED", "FAULT"))):
        cs = sorted(table)
        if cs:
            ax.step(cs, [table[c][0] for c in cs], where="post", lw=1.2, label="mode")
            flagged = [c for c in cs if table[c][1] & (0xFF if label == "controller" else 0x83) and
                       (label == "plant" or table[c][1] & 0x83)]
            ax.plot(flagged, [table[c][0] + 0.15 for c in flagged], "|", color="tab:red", ms=6, label="flagged")
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.set_ylabel(label)
        if r.onset is not None:
            ax.axvspan(r.onset, r.clear, color="tab:orange", alpha=0.2, label="fault")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[1].set_xlabel("plant cycle (10 ms)")
    fig.suptitle(f"{r.name} ({r.mode}): detect {_fmt(r.detect)}, safe {_fmt(r.safe)}, recover {_fmt(r.recover)} "
                 f"cycles — {r.verdict}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser) -> None:
    parser.add_argument("--mode", default="both", choices=["lockstep", "realtime", "both"],
                        help="run the bus and process faults in lockstep, in real time, or both (default both)")
    parser.add_argument("--only", nargs="+", choices=NAMES, metavar="NAME",
                        help="run only these faults: " + ", ".join(NAMES))
    parser.add_argument("--out", default="out/campaign", type=argtypes.output_dir, metavar="DIR",
                        help="write campaign.md, campaign.json and a timeline PNG per fault here "
                             "(default out/campaign)")
    parser.add_argument("--seed", type=argtypes.number(int, lo=0, hi=2**32 - 1), default=0, metavar="N",
                        help="seed of the random faults (default 0)")
    parser.add_argument("--no-rt", action="store_true", help="real-time services without SCHED_FIFO")
    parser.add_argument("--list", action="store_true", help="list the faults and exit")


def run_case(case: Case, mode: str, workdir: Path, *, rt: bool = True, seed: int = 0) -> tuple[Result, dict]:
    t0 = time.monotonic()
    if case.kind == "bus":
        res, extra = run_bus_case(case, mode, workdir, rt=rt, seed=seed)
    elif case.kind == "process":
        res, extra = run_process_case(case, mode, workdir, rt=rt)
    elif case.kind == "service":
        from hil_cli.campaign_services import run_service_case

        res, extra = run_service_case(case, mode, workdir, rt=rt)
    else:
        res, extra = run_file_case(case, workdir)
    res.wall_s = round(time.monotonic() - t0, 1)
    return res, extra


def plan(only, mode: str) -> list[tuple[Case, str]]:
    modes = ("lockstep", "realtime") if mode == "both" else (mode,)
    out = []
    for case in ALL_CASES:
        if only and case.name not in only:
            continue
        for m in (("startup",) if case.kind == "file" else modes):
            if m in case.modes or case.kind == "file":
                out.append((case, m))
    return out


def run(args) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    if args.list:
        for c in ALL_CASES:
            print(f"{c.name:20s} {c.kind:8s} {c.what}")
        return 0
    import logging

    for name in ("hil.localbus", "hil.hubclient"):   # the observers' reconnect notices
        logging.getLogger(name).setLevel(logging.ERROR)
    console = Console(stderr=True)
    runs = plan(args.only, args.mode)
    out = Path(args.out)
    results, extras = [], {}
    workdir = Path(tempfile.mkdtemp(prefix="hil-campaign-"))
    env_port = os.environ.get("HIL_ZENOH_BASE_PORT")
    if env_port is None:
        from hil.telemetry.session import free_base_port

        os.environ["HIL_ZENOH_BASE_PORT"] = str(free_base_port())
    try:
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeElapsedColumn(), console=console, transient=False) as progress:
            task = progress.add_task("campaign", total=len(runs))
            for case, mode in runs:
                progress.update(task, description=f"{case.name} ({mode})")
                res, extra = run_case(case, mode, workdir, rt=not args.no_rt, seed=args.seed)
                results.append(res)
                extras[(case.name, mode)] = extra
                progress.console.print(f"{res.name:20s} {res.mode:9s} detect {_fmt(res.detect):>3s} safe "
                                       f"{_fmt(res.safe):>3s} recover {_fmt(res.recover):>3s} lost "
                                       f"{_fmt(res.lost_outside):>3s}  {res.verdict}"
                                       + (f"  ({'; '.join(res.failures) or res.error})" if res.verdict != "met"
                                          else ""))
                progress.advance(task)
    except KeyboardInterrupt:
        console.print("hil campaign: interrupted; writing what was measured")
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    write_report(results, out, extras)
    met = sum(r.verdict == "met" for r in results)
    console.print(f"hil campaign: {met} of {len(results)} met; {out / 'campaign.md'}")
    return 0 if met == len(results) else 1
