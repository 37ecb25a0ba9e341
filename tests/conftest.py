import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

from hil.contract import load_codec
from hil.hub import hub_reachable
from hil.supervise import free_port
from tests.qemu_guest import guest_dir, qemu_session_guest, vcan_guest  # noqa: F401  (the session's QEMU guest)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Under pytest-xdist (`-n 2`) each worker gets its own runtime directory, so the local buses and private files
# of tests running at the same time on two workers never share a socket name.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER")
if _WORKER:
    _runtime = os.path.join(tempfile.gettempdir(), f"hil-{os.getuid()}-{_WORKER}")
    os.makedirs(_runtime, mode=0o700, exist_ok=True)
    os.environ["XDG_RUNTIME_DIR"] = _runtime

# The suite under load: `--cpu-hogs N` (or HIL_TEST_CPU_HOGS=N) runs N CPU-bound processes beside
# the whole session, so `./dev test --cpu-hogs 2` is the busy-machine run. HIL_TEST_TIMEOUT_SCALE stretches
# the guard timeouts of the waiting helpers (`scaled`); with hogs and no explicit scale it is 2.
_HOG = "while True:\n    pass\n"


def _env_number(name: str, kind, default):
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    try:
        value = kind(raw)
    except ValueError:
        raise pytest.UsageError(f"{name}={raw!r} is not {'a whole number' if kind is int else 'a number'}") from None
    if value < 0 or (kind is float and not value > 0):
        raise pytest.UsageError(f"{name}={raw!r} must be positive")
    return value


def pytest_addoption(parser):
    parser.addoption("--cpu-hogs", type=int, metavar="N", default=None,
                     help="run N CPU-bound processes beside the session (default: $HIL_TEST_CPU_HOGS or 0)")


def _timeout_scale(hogs: int) -> float:
    return _env_number("HIL_TEST_TIMEOUT_SCALE", float, 2.0 if hogs else 1.0)


TIMEOUT_SCALE = _timeout_scale(_env_number("HIL_TEST_CPU_HOGS", int, 0))


def scaled(seconds: float) -> float:
    """A guard timeout stretched by the session's timeout scale (a busy machine is slower, not wrong)."""
    return seconds * TIMEOUT_SCALE


def pytest_configure(config):
    global TIMEOUT_SCALE
    hogs = config.getoption("--cpu-hogs")
    hogs = _env_number("HIL_TEST_CPU_HOGS", int, 0) if hogs is None else hogs
    if hogs < 0 or hogs > 64:
        raise pytest.UsageError(f"--cpu-hogs {hogs}: allowed 0..64")
    TIMEOUT_SCALE = _timeout_scale(hogs)
    # Subprocess-started test helpers read the same scale.
    os.environ["HIL_TEST_TIMEOUT_SCALE"] = repr(TIMEOUT_SCALE)
    # The hogs run once, beside the whole session: in the xdist controller, not in each worker.
    config._hil_hogs = [] if _WORKER else [subprocess.Popen([sys.executable, "-c", _HOG], stdin=subprocess.DEVNULL)
                                           for _ in range(hogs)]


# The two long groups go first (after pytest-randomly's shuffle, which runs before this hook): xdist hands the
# groups out in collection order, and a group of 4-6 minutes drawn last left one worker running alone at the end.
_FIRST = ("browser", "qemu")


def _group(item) -> str:
    # The browser files run one after another too: two Chromiums at once on two cores starve both pages.
    return ("qemu" if item.get_closest_marker("qemu") else
            "browser" if item.get_closest_marker("browser") else item.nodeid.split("::")[0])


def pytest_collection_modifyitems(config, items):
    # `--dist loadgroup`: a file's tests stay on one worker (module fixtures: one browser, one stack) and every
    # QEMU test runs on the worker that booted the session's guest.
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    items.sort(key=lambda item: _FIRST.index(g) if (g := _group(item)) in _FIRST else len(_FIRST))


def pytest_report_header(config):
    hogs = getattr(config, "_hil_hogs", [])
    pids = ", ".join(str(h.pid) for h in hogs) or "none"
    return f"hil: {len(hogs)} CPU hog(s) beside the suite (PIDs {pids}); timeout scale {TIMEOUT_SCALE:g}"


def pytest_unconfigure(config):
    for hog in getattr(config, "_hil_hogs", []):
        stop_process(hog, signal.SIGTERM, 5)


def assert_identical_runs(a, b) -> None:
    """Two RunResults hold the same trajectories bit for bit (every plant array, every controller array of b)."""
    assert a.log.keys() == b.log.keys()
    for key in a.log:
        assert np.array_equal(a.log[key], b.log[key]), f"plant {key} differs"
    for key in b.controller:
        assert np.array_equal(a.controller[key], b.controller[key]), f"controller {key} differs"



@pytest.fixture
def zpair():
    """Two connected loopback Zenoh sessions (a listener, "plant", and a connector, "dashboard") on a free port."""
    from hil.telemetry.session import open_session  # why: zenoh only for the tests that use it

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session("plant", listen=[ep], connect=[])
    b = open_session("dashboard", listen=[], connect=[ep])
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture
def codec():
    return load_codec()


@pytest.fixture
def hub_port():
    """A hub on a free loopback port, started as its own process and stopped (by PID) afterwards."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "hil.hub", "--port", str(port)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while not hub_reachable("127.0.0.1", port):
            assert proc.poll() is None, "hub exited at start"
            assert time.monotonic() < deadline, "hub did not come up"
            time.sleep(0.05)
        yield port, proc
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def stop_process(proc: subprocess.Popen, sig: int, timeout_s: float) -> int | None:
    """Ask a process this test started to stop with `sig`; kill it (by PID) if it has not ended after `timeout_s`.
    Returns its exit code (negative: the signal that ended it)."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
    return proc.returncode


@pytest.fixture
def procs():
    """Processes a test starts; killed (by PID) at the end if still running, even when the test fails."""
    started = []
    yield started
    for p in started:
        if p.poll() is None:
            p.kill()
        p.wait(10)


@pytest.fixture
def start_broker(tmp_path):
    """Start a local bus broker process on a fresh socket, timed at `bitrate_bps` (default 500 kbit/s, 0: the
    instant relay); each is stopped by its PID afterwards."""
    from hil.bus import LocalBrokerProcess

    started: list = []

    def start(bitrate_bps: int = 500_000, **opts) -> str:
        path = str(tmp_path / f"bus{len(started)}.sock")
        started.append(LocalBrokerProcess(path, timeout_s=scaled(20), bitrate_bps=bitrate_bps, **opts))
        return path

    yield start
    for broker in reversed(started):
        broker.close()


@pytest.fixture
def buses():
    """Local bus nodes (python-can LocalBus) a test opens on a broker's channel; shut down afterwards."""
    from hil import localbus

    opened: list = []

    def bus(channel: str, name: str, **kw):
        b = localbus.LocalBus(channel, node_name=name, **kw)
        opened.append(b)
        return b

    yield bus
    for b in opened:
        b.shutdown()
