"""Acceptance of the main job against a live `hil up`: browser end to end, loopback only, clean Ctrl-C."""

import os
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest

from hil.supervise import free_port
from tests.conftest import ROOT, scaled
from tests.dashboard.dashlib import browser_host_fixture
from tests.netcheck import igmp_groups, listening_addresses, non_loopback

pytestmark = pytest.mark.slow
browser_host = browser_host_fixture()




@pytest.mark.browser
def test_browser_drives_a_live_stack_and_calibration_reaches_the_controller(browser_host, tmp_path):
    shot = (os.path.join(ROOT, "docs", "dashboard.png") if os.environ.get("HIL_UPDATE_SCREENSHOT") == "1"
            else str(tmp_path / "dashboard.png"))
    # Chromium, the stack and the checks all run in the browser host's network namespace: only loopback.
    res = browser_host.run("tests.dashboard.live_stack_scenario:scenario", screenshot=shot, timeout_s=420)
    assert res["canvas_count"] >= 1 + 7 and res["uplot_count"] == 7  # the 3D canvas and the plots
    assert res["run_started"], "Start did not put the plant into RUNNING on the bus"
    # Calibration: the dashboard's write is what the controller runs, per the calibration plane and the bus.
    assert res["lambda_after"] == res["lambda_expected"] != res["lambda_before"]
    assert res["version_after"] == (res["version_before"] + 1) % 65536
    assert res["bus_saw_version"], "CTRL_STATUS.ParamVersion never showed the committed version"
    # Out of range: a visible error, nothing changed.
    assert "out of range" in res["error_text"]
    assert res["lambda_after_refused"] == res["lambda_expected"]
    assert res["version_after_refused"] == res["version_after"] == res["bus_version_after_refused"]
    assert res["up_returncode"] == 0
    assert os.path.getsize(shot) > 20_000


class Up:
    def __init__(self, *extra):
        self.http, self.hub = free_port(), free_port()
        # Its own Zenoh port plan, so a stack left running elsewhere on this machine cannot interfere.
        env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(20000 + (os.getpid() % 2000) * 10))
        self.proc = subprocess.Popen([sys.executable, "-m", "hil_cli", "up", "--bus", "hub",
                                      "--hub-port", str(self.hub), "--port",
                                      str(self.http), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env)
        self.lines = []
        threading.Thread(target=lambda: [self.lines.append(x) for x in self.proc.stdout], daemon=True).start()

    def wait_ready(self, timeout_s=90):
        deadline = time.monotonic() + scaled(timeout_s)
        while time.monotonic() < deadline:
            if any("dashboard http" in line for line in self.lines):
                return
            assert self.proc.poll() is None, "".join(self.lines)
            time.sleep(0.1)
        raise AssertionError("hil up did not come up:\n" + "".join(self.lines))

    def descendants(self):
        return psutil.Process(self.proc.pid).children(recursive=True)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(scaled(40))
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def up():
    started = []

    def start(*extra):
        u = Up(*extra)
        started.append(u)
        return u

    yield start
    for u in started:
        for child in (u.descendants() if u.proc.poll() is None else []):
            child.kill()
        u.stop()


def test_no_stack_socket_listens_beyond_loopback_and_no_multicast_group_is_joined(up):
    groups_before = igmp_groups()
    stack = up()
    stack.wait_ready()
    # Every listener up: the hub, the web server and the Zenoh sessions of the plant, controller and dashboard.
    deadline = time.monotonic() + scaled(30)
    while True:
        pids = [stack.proc.pid, *(c.pid for c in stack.descendants())]
        addresses = listening_addresses(pids)
        ports = {a[2] for a in addresses}
        if {stack.hub, stack.http} <= ports and len(addresses) >= 5:
            break
        assert time.monotonic() < deadline, f"the stack's listeners never all came up: {addresses}"
        time.sleep(0.1)
    assert len(pids) >= 5  # hil up, hub, controller, plant, dashboard
    assert non_loopback(addresses) == [], addresses
    udp = [(pid, c.laddr) for pid in pids for c in psutil.Process(pid).net_connections(kind="udp")]
    assert udp == [], f"UDP sockets (multicast scouting?): {udp}"
    assert igmp_groups() <= groups_before, "a multicast group was joined"


def test_ctrl_c_stops_everything_and_leaves_no_process(up):
    stack = up()
    stack.wait_ready()
    children = stack.descendants()
    assert len(children) >= 4
    stack.proc.send_signal(signal.SIGINT)
    stack.proc.wait(scaled(40))
    assert stack.proc.returncode == 0, "".join(stack.lines)
    time.sleep(0.5)
    alive = [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert alive == [], [c.cmdline() for c in alive]
