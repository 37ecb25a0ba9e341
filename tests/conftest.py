import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from hil.contract import load_codec
from hil.hub import hub_reachable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def assert_identical_runs(a, b) -> None:
    """Two RunResults hold the same trajectories bit for bit (every plant array, every controller array of b)."""
    assert a.log.keys() == b.log.keys()
    for key in a.log:
        assert np.array_equal(a.log[key], b.log[key]), f"plant {key} differs"
    for key in b.controller:
        assert np.array_equal(a.controller[key], b.controller[key]), f"controller {key} differs"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
