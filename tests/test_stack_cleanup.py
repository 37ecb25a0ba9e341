"""The main job cleans up whatever happens: `hil up` killed with SIGKILL, hung up (SIGHUP), or
stopped with Ctrl-C after its stdout was closed leaves no process and no port behind within 5 s; every
service started alone stops cleanly on SIGHUP with its stdout closed; one line at a time on stdout.

Processes are found as descendants of the PID started here (from /proc, recorded before any signal) and
ended, when a test fails, by that PID only, and only if it is still the same process (its start time)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from hil import localbus
from hil.supervise import free_port
from hil.telemetry.session import ROLES, free_base_port
from tests.conftest import ROOT

DEADLINE_S = 5.0        # everything gone this long after the signal (polled, not slept)
STARTUP_S = 150.0       # a shared two-core machine: generous, and only an upper bound


def _start_time(pid: int) -> int | None:
    """Start time of `pid` in clock ticks (field 22 of /proc/PID/stat), None when it is gone or a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = stat.rsplit(") ", 1)[1].split()
    return None if fields[0] in ("Z", "X") else int(fields[19])


def _children(pid: int) -> list[int]:
    kids = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return kids
    for tid in tasks:
        with contextlib.suppress(FileNotFoundError):
            kids += [int(k) for k in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()]
    return kids


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except FileNotFoundError:
        return "?"


class Tracked:
    """A process started here and every descendant seen so far, each as (pid, start time)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc = proc
        self.seen: dict[int, int] = {}
        self.snapshot()

    def snapshot(self) -> None:
        todo = [self.proc.pid]
        while todo:
            for kid in _children(todo.pop()):
                start = _start_time(kid)
                if start is not None:
                    self.seen.setdefault(kid, start)
                    todo.append(kid)

    def alive(self) -> dict[int, str]:
        return {pid: _cmdline(pid) for pid, start in self.seen.items() if _start_time(pid) == start}

    def kill_all(self) -> None:
        if self.proc.poll() is None:
            self.snapshot()
            self.proc.kill()
        self.proc.wait(10)
        for pid in self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def tracked():
    """Processes a test starts, with their descendants: SIGKILLed by recorded PID at the end if still there."""
    started: list[Tracked] = []
    yield started
    for t in started:
        t.kill_all()


def _listening(ports: set[int]) -> list[str]:
    """Loopback/any sockets bound to `ports`: TCP in LISTEN, UDP bound (from /proc/net, this namespace)."""
    held = []
    for name in ("tcp", "tcp6", "udp", "udp6"):
        try:
            rows = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except FileNotFoundError:
            continue
        for row in rows:
            cols = row.split()
            port = int(cols[1].rsplit(":", 1)[1], 16)
            if port in ports and (name.startswith("udp") or cols[3] == "0A"):
                held.append(f"{name} {port}")
    return held


def _read_until(stream, marker: str, lines: list[str]) -> threading.Event:
    """Read lines into `lines` until one contains `marker`, then stop reading (the caller may close)."""
    seen = threading.Event()

    def pump():
        for line in stream:
            lines.append(line.rstrip("\n"))
            if marker in line:
                seen.set()
                return

    threading.Thread(target=pump, daemon=True).start()
    return seen


def _wait_ready(t: Tracked, seen: threading.Event, lines: list[str], what: str) -> None:
    deadline = time.monotonic() + STARTUP_S
    while not seen.wait(0.1):
        t.snapshot()   # so that a start that fails halfway still leaves PIDs to clean up
        assert t.proc.poll() is None, f"{what} exited at start:\n" + "\n".join(lines[-30:])
        assert time.monotonic() < deadline, f"{what} did not get ready:\n" + "\n".join(lines[-30:])
    t.snapshot()


def _wait_gone(t: Tracked, ports: set[int], start: float, extra=lambda: []) -> tuple[dict, list]:
    """Poll until no tracked process is alive and no port is held, or the deadline passes."""
    while True:
        if t.proc.poll() is None:
            t.snapshot()   # a child it starts while stopping counts as well
        alive, held = t.alive(), _listening(ports) + extra()
        if (not alive and not held) or time.monotonic() - start > DEADLINE_S:
            return alive, held
        time.sleep(0.05)


def _up(tracked, tmp_path, *extra, ready="Ctrl-C stops") -> tuple[Tracked, list[str], set[int], str]:
    base, http = free_base_port(), free_port()
    channel = f"cleanup-{uuid.uuid4().hex[:8]}"
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(base))
    env.pop("HIL_UP_VERBOSE", None)
    with (tmp_path / "up.err").open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "hil_cli", "up", "--no-rt", "--port", str(http), "--channel",
                                 channel, *extra], cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=err, text=True)
    t = Tracked(proc)
    tracked.append(t)
    lines: list[str] = []
    _wait_ready(t, _read_until(proc.stdout, ready, lines), lines, "hil up")
    ports = {http, *range(base, base + len(ROLES))}
    return t, lines, ports, channel


def _check_stack_started(t: Tracked, lines: list[str], broker: str) -> None:
    cmds = list(t.alive().values())
    for name in (broker, "controller_svc", "plant serve", "dashboard"):
        assert sum(name in c for c in cmds) == 1, f"{name} not among {cmds}"
    url = [line for line in lines if "dashboard http" in line]
    assert len(url) == 1 and re.fullmatch(r"hil up: controller pid \d+, plant pid \d+, "
                                          r"dashboard http://127\.0\.0\.1:\d+/", url[0]), lines


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGKILL", "SIGHUP", "SIGINT with stdout closed"])
def test_hil_up_leaves_nothing_behind(tracked, tmp_path, how):
    t, lines, ports, channel = _up(tracked, tmp_path)
    _check_stack_started(t, lines, "hil.localbus")
    assert _listening(ports), "the stack should hold its ports while it runs"
    if how == "SIGINT with stdout closed":
        t.proc.stdout.close()
    start = time.monotonic()
    t.proc.send_signal({"SIGKILL": signal.SIGKILL, "SIGHUP": signal.SIGHUP}.get(how, signal.SIGINT))
    alive, held = _wait_gone(t, ports, start,
                             lambda: [f"local bus {channel}"] if localbus.broker_reachable(channel) else [])
    assert alive == {} and held == [], f"{how}: left after {DEADLINE_S} s: {alive} {held}"
    rc = t.proc.wait(max(0.1, DEADLINE_S - (time.monotonic() - start)))
    err = (tmp_path / "up.err").read_text()
    if how == "SIGKILL":
        assert rc == -signal.SIGKILL
    else:
        assert rc == 0, err
        assert "Traceback" not in err and "Exception ignored" not in err, err


@pytest.mark.slow
def test_hil_up_killed_on_the_hub_frees_the_hub_port(tracked, tmp_path):
    hub = free_port()
    t, lines, ports, _ = _up(tracked, tmp_path, "--bus", "hub", "--hub-port", str(hub))
    _check_stack_started(t, lines, "hil.hub")
    assert _listening({hub})
    start = time.monotonic()
    t.proc.kill()
    alive, held = _wait_gone(t, ports | {hub}, start)
    assert alive == {} and held == [], f"left after {DEADLINE_S} s: {alive} {held}"


@pytest.mark.slow
def test_a_dashboard_that_does_not_stop_is_killed_and_named_and_the_stack_still_ends_in_time(tracked, tmp_path):
    from hil_cli.stack import DASHBOARD_STOP_S

    t, lines, ports, channel = _up(tracked, tmp_path)
    _check_stack_started(t, lines, "hil.localbus")
    (dash,) = [pid for pid, cmd in t.alive().items() if "dashboard --port" in cmd]
    os.kill(dash, signal.SIGSTOP)     # frozen: it cannot act on SIGTERM
    start = time.monotonic()
    t.proc.send_signal(signal.SIGHUP)
    alive, held = _wait_gone(t, ports, start,
                             lambda: [f"local bus {channel}"] if localbus.broker_reachable(channel) else [])
    assert alive == {} and held == [], f"left after {DEADLINE_S} s: {alive} {held}"
    assert t.proc.wait(max(0.1, DEADLINE_S - (time.monotonic() - start))) == 0
    err = (tmp_path / "up.err").read_text()
    assert f"the dashboard did not stop within {DASHBOARD_STOP_S:g} s and was killed" in err, err


@pytest.mark.slow
def test_ctrl_c_while_the_stack_starts_stops_what_started(tracked, tmp_path):
    t, _, ports, channel = _up(tracked, tmp_path, ready="hil up: bus on")
    start = time.monotonic()
    t.proc.send_signal(signal.SIGINT)
    alive, held = _wait_gone(t, ports, start,
                             lambda: [f"local bus {channel}"] if localbus.broker_reachable(channel) else [])
    assert alive == {} and held == [], f"left after {DEADLINE_S} s: {alive} {held}"
    assert t.proc.wait(max(0.1, DEADLINE_S - (time.monotonic() - start))) == 0, (tmp_path / "up.err").read_text()


def _service_argv(name: str, tmp_path: Path, channel: str, http: int) -> tuple[list[str], str]:
    bus = ["--bus", "local", "--channel", channel]
    return {
        "plant": (["-m", "hil_cli", "plant", "serve", "--no-rt", "--autostart", *bus], "READY"),
        "controller": (["-m", "controller_svc", "--telemetry", "--no-rt", *bus], "READY"),
        "dashboard": (["-m", "dashboard", "--port", str(http)], "dashboard on"),
        "recorder": (["-m", "hil_cli", "record", "--out", str(tmp_path / "rec"), *bus], "READY"),
    }[name]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["plant", "controller", "dashboard", "recorder"])
def test_service_alone_stops_cleanly_on_sighup_with_its_stdout_closed(tracked, tmp_path, name):
    base, http = free_base_port(), free_port()
    channel = f"alone-{uuid.uuid4().hex[:8]}"
    argv, marker = _service_argv(name, tmp_path, channel, http)
    err_path = tmp_path / "err"
    with err_path.open("w") as err:
        proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=dict(os.environ, HIL_ZENOH_BASE_PORT=str(base)),
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err, text=True)
    t = Tracked(proc)
    tracked.append(t)
    lines: list[str] = []
    _wait_ready(t, _read_until(proc.stdout, marker, lines), lines, name)
    proc.stdout.close()   # what a closed terminal or a finished `| head` leaves it with
    start = time.monotonic()
    proc.send_signal(signal.SIGHUP)
    try:
        rc = proc.wait(DEADLINE_S)
    except subprocess.TimeoutExpired:
        rc = None
    err = err_path.read_text()
    assert rc == 0, f"{name}: exit {rc} after SIGHUP with stdout closed:\n{err[-3000:]}"
    assert "Traceback" not in err and "Exception ignored" not in err, err[-3000:]
    alive, held = _wait_gone(t, {http, *range(base, base + len(ROLES))}, start)
    assert alive == {} and held == [], f"{name}: left behind: {alive} {held}"


def test_a_lifeline_child_that_ignores_sigterm_still_ends(tracked, tmp_path):
    (tmp_path / "stubborn.py").write_text(
        "import signal, sys, time\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "print('READY', flush=True)\n"
        "time.sleep(600)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), ROOT]))
    proc = subprocess.Popen([sys.executable, "-m", "hil.proc", "stubborn"], cwd=ROOT, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    t = Tracked(proc)
    tracked.append(t)
    assert proc.stdout.readline().strip() == "READY"
    proc.stdin.close()   # the starter is gone
    assert proc.wait(10) == 1   # the lifeline's grace ran out: it exits on its own


def test_console_writes_whole_lines_from_many_threads(tmp_path):
    script = (
        "import threading\n"
        "from hil.proc import Console\n"
        "c = Console()\n"
        "def talk(i):\n"
        "    for j in range(300):\n"
        "        c.say(f'thread {i} line {j} ' + 'x' * (j % 97))\n"
        "ts = [threading.Thread(target=talk, args=(i,)) for i in range(6)]\n"
        "[t.start() for t in ts]\n"
        "[t.join() for t in ts]\n")
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 6 * 300
    assert all(re.fullmatch(r"thread \d line (\d+) x*", line) and
               len(line.split(" ", 4)[-1]) == int(line.split()[3]) % 97 for line in lines)


def test_console_on_a_closed_stdout_goes_on_quietly():
    r, w = os.pipe()
    script = ("import sys\nfrom hil.proc import Console\nc = Console()\n"
              "for i in range(20000):\n    c.say('line %d' % i)\n"
              "c.err('still here, stdout closed: %s' % c.stdout_closed)\n")
    os.close(r)   # the reader is gone before anything is written
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, stdout=w, stderr=subprocess.PIPE, text=True,
                         timeout=60)
    os.close(w)
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip() == "still here, stdout closed: True"



@pytest.mark.slow
def test_a_second_hil_up_on_the_same_bus_is_refused(tracked, tmp_path):
    """Two stacks on one local bus (the default channel of both) answered each other's frames: the car of one ran
    backwards at 78 km/h while the other's controller timed out. The second must refuse, the first go on."""
    t, _lines, _ports, channel = _up(tracked, tmp_path, "--no-dashboard")
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(free_base_port()))
    second = subprocess.run([sys.executable, "-m", "hil_cli", "up", "--no-rt", "--no-dashboard", "--channel", channel,
                             "--duration", "30"], cwd=ROOT, env=env, stdin=subprocess.DEVNULL, capture_output=True,
                            text=True, timeout=120)
    assert second.returncode == 2, second.stdout + second.stderr
    # whichever of the first stack's two status frames the check heard first
    assert re.search(r"already carries a (plant's PLANT_STATUS|controller's CTRL_STATUS)", second.stderr), second.stderr
    assert "Traceback" not in second.stderr
    assert t.proc.poll() is None, "the first stack must keep running"
    assert sum("plant serve" in c for c in t.alive().values()) == 1


@pytest.mark.slow
def test_hil_up_starts_the_controller_on_a_params_file(tracked, tmp_path, monkeypatch):
    """`hil up --params-file` (what `hil tune` and the dashboard's Save set write): the running controller's
    working page holds the file's value, read back over the calibration plane; a refused file stops nothing."""
    from controller_svc.calibration import CalibrationClient
    from controller_svc.params.store import ParameterStore
    from hil.telemetry.session import open_session

    name, value = "smc.reaching_gain_lambda_1ps", 37.0
    store = ParameterStore()
    store.stage(name, value, source="test")
    assert store.commit().error is None
    path = tmp_path / "tuned.json"
    store.save_json(path)
    bad = subprocess.run([sys.executable, "-m", "hil_cli", "up", "--params-file", str(tmp_path / "up.err"),
                          "--channel", f"params-{uuid.uuid4().hex[:8]}"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "--params-file" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr

    t, _, ports, _ = _up(tracked, tmp_path, "--no-autostart", "--params-file", str(path))
    http = int(t.proc.args[t.proc.args.index("--port") + 1])
    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(min(ports - {http})))  # the stack's Zenoh port plan
    session = open_session("recorder")
    try:
        got = CalibrationClient(session, timeout_s=10.0).get(name)
    finally:
        session.close()
    assert got == value
    t.proc.send_signal(signal.SIGINT)
    assert t.proc.wait(30) == 0
