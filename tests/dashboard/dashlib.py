"""What the dashboard tests share: waiting for state, acting until a state holds, a dashboard over a fake stack,
headless Chromium, and the module-scoped host that runs a module's browser scenarios on one Chromium."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import pytest

from hil.supervise import free_port
from rig.browser import CHROMIUM, CHROMIUM_FLAGS
from tests.conftest import ROOT, scaled, stop_process

VIEWPORT = {"width": 1500, "height": 950}


@contextlib.contextmanager
def chromium_profile():
    """A throwaway Chromium profile directory. Chromium's helper processes can still write into it for a moment
    after the browser has closed (under load: "OSError: Directory not empty: 'Default'" from TemporaryDirectory,
    failing a scenario that had passed), so its removal is retried for a while, then left to /tmp's cleaning."""
    path = tempfile.mkdtemp(prefix="hil-chromium-")
    try:
        yield path
    finally:
        deadline = time.monotonic() + scaled(10)
        while True:
            try:
                shutil.rmtree(path)
                break
            except FileNotFoundError:
                break
            except OSError:
                if time.monotonic() > deadline:
                    shutil.rmtree(path, ignore_errors=True)
                    break
                time.sleep(0.2)


def ms(seconds: float) -> int:
    """A Playwright timeout (ms) for a wait of `seconds` on an idle machine, stretched by the session's scale."""
    return int(scaled(seconds) * 1000)


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05) -> bool:
    """Poll ``predicate`` until it is true (True) or ``timeout_s`` passes (False): for scenario scripts that
    report what went wrong instead of failing at the first miss."""
    deadline = time.monotonic() + scaled(timeout_s)
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return False


def click(locator, attempts: int = 3) -> None:
    """Click without waiting for navigations afterwards (none comes: a button or a checkbox), retrying only
    what failed before the click (a software-rendered page under load re-lays out while it streams)."""
    for i in range(attempts):
        try:
            locator.click(timeout=60_000, no_wait_after=True)
            return
        except Exception:
            if i == attempts - 1:
                raise
            time.sleep(0.5)


def act_until(action, done, *, what: str, timeout_s: float = 20.0, attempts: int = 3) -> None:
    """Do ``action`` (a step on the page) until ``done`` holds, waiting up to ``timeout_s`` for it after each try.
    ``done``: a function of the state in this process (polled), or a Playwright locator to become visible (waited
    for by Playwright in the page, not polled: each read is a round trip to a busy page). A try is made again only
    after ``done`` has been read again and does not hold: the wait that timed out read it last, and a try that
    raised is followed by one read (a click that landed late must not be clicked twice). Raises RuntimeError."""
    if callable(done):
        holds, wait = done, (lambda: wait_until(done, timeout_s))
    else:
        holds, wait = done.is_visible, (lambda: _visible_within(done, timeout_s))
    last: Exception | None = None
    for _ in range(attempts):
        try:
            action()
        except Exception as exc:  # Playwright's errors: the element moved, was covered, or the page re-rendered
            last = exc
            if holds():
                return
            print(f"{time.monotonic():.1f} {what}: {exc}; trying again", file=sys.stderr, flush=True)
            time.sleep(0.5)
            continue
        if wait():
            return
        print(f"{time.monotonic():.1f} {what}: not yet after {scaled(timeout_s):.0f} s; trying again",
              file=sys.stderr, flush=True)
    raise RuntimeError(f"{what}: not done after {attempts} tries" + (f" (last error: {last})" if last else ""))


def _visible_within(locator, timeout_s: float) -> bool:
    try:
        locator.wait_for(state="visible", timeout=ms(timeout_s))
        return True
    except Exception:  # Playwright's TimeoutError
        return False


def choose_option(page, label: str, option: str, chosen, *, what: str, timeout_s: float = 20.0) -> None:
    """Choose ``option`` in the dropdown labelled ``label``: open it, wait for the list to show the option, click
    the option; until ``chosen`` holds (re-read before each retry, see act_until)."""
    field = page.get_by_label(label)
    entry = page.get_by_role("option", name=option, exact=True)

    def choose() -> None:
        if not entry.is_visible():  # not open yet (or closed by a re-render): open it
            field.click(timeout=ms(20), no_wait_after=True)
        entry.wait_for(state="visible", timeout=ms(10))
        entry.click(timeout=ms(10), no_wait_after=True)

    act_until(choose, chosen, what=what, timeout_s=timeout_s)


def wait_for(cond, timeout_s: float = 20.0, what: str = "condition", poll_s: float = 0.05):
    """Poll ``cond`` until it returns something true (returned), failing after ``timeout_s``."""
    deadline = time.monotonic() + scaled(timeout_s)
    while True:
        value = cond()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll_s)


@contextlib.contextmanager
def fake_dashboard(*, loop_runs: bool = True, scenario: str = "hdlc"):
    """A Dashboard on a loopback viser server fed by a FakeStack over a private Zenoh pair: (fake, dash, server),
    once every parameter input is built; everything is closed on exit."""
    import viser

    from dashboard.app import Dashboard
    from dashboard.devstack import FakeStack
    from hil.telemetry.session import open_session

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session("plant", listen=[ep], connect=[])
    b = open_session("dashboard", listen=[], connect=[ep])
    fake = FakeStack(a, scenario=scenario, loop_runs=loop_runs).start()
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    # The calibration's reply within 10 s, not the product's 3: an Apply came back empty in a CI run beside a hog
    # (17 min of tests), most likely that timeout; no test here times the calibration.
    dash = Dashboard(server, b, scenario=scenario, calib_timeout_s=scaled(10.0)).start()
    try:
        wait_for(lambda: len(dash.params) == len(fake.store.specs()), what="parameter inputs")
        yield fake, dash, server
    finally:
        dash.close()
        server.stop()
        fake.close()
        b.close()
        a.close()


def launch_chromium(pw, profile: str, *, executable: str = CHROMIUM, viewport: dict | None = None):
    """Debian's Chromium, headless, with hil bench's flags (run it inside `unshare -n`)."""
    return pw.chromium.launch_persistent_context(profile, executable_path=executable, headless=True,
                                                 args=list(CHROMIUM_FLAGS), viewport=viewport or VIEWPORT)


class BrowserHost:
    """``tests/dashboard/browser_host.py`` in a network namespace of its own with only loopback (``unshare -n``):
    one Chromium for the scenarios a test module runs on it (``run``), and the resources they share."""

    def __init__(self, env: dict | None = None, start_timeout_s: float = 120.0) -> None:
        # Lives as long as the host; appended to by it, so reading it back never moves where the host writes.
        self._stderr = tempfile.TemporaryFile(mode="a+", prefix="hil-browser-host-")  # noqa: SIM115
        argv = " ".join(shlex.quote(a) for a in (sys.executable, "tests/dashboard/browser_host.py"))
        self.proc = subprocess.Popen(["unshare", "-n", "sh", "-c", f"ip link set lo up && exec {argv}"], cwd=ROOT,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
                                     env=env)
        self._lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self._reply(start_timeout_s, "the browser host to start")

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def stderr_tail(self, chars: int = 4000) -> str:
        if self._stderr.closed:
            return ""
        self._stderr.flush()
        self._stderr.seek(0)
        return self._stderr.read()[-chars:]

    def _reply(self, timeout_s: float, what: str) -> dict:
        try:
            line = self._lines.get(timeout=scaled(timeout_s))
        except queue.Empty:
            tail = self.stderr_tail()
            self.close()
            raise AssertionError(f"timed out waiting for {what}:\n{tail}") from None
        if line is None:
            raise AssertionError(f"the browser host ended (exit {self.proc.wait()}) before {what}:\n"
                                 f"{self.stderr_tail()}")
        return json.loads(line)

    def run(self, call: str, *, timeout_s: float, **kwargs) -> dict:
        """Run the scenario ``call`` ("module:function") with ``kwargs``; its observations, failing the test with
        the scenario's errors (and the host's last output) if it lists any."""
        assert self.proc.poll() is None, f"the browser host has ended:\n{self.stderr_tail()}"
        self.proc.stdin.write(json.dumps({"call": call, "kwargs": kwargs}) + "\n")
        self.proc.stdin.flush()
        res = self._reply(timeout_s, call)
        assert res.get("errors", []) == [], (res, self.stderr_tail())
        return res

    def close(self) -> None:
        """Close its input (it closes its scenarios' resources and Chromium, then exits); stopped by PID if not."""
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            try:
                self.proc.wait(scaled(30))
            except subprocess.TimeoutExpired:
                stop_process(self.proc, signal.SIGTERM, scaled(10))
        if not self._stderr.closed:
            self._stderr.close()


def browser_host_fixture(env=None):
    """A module-scoped ``browser_host`` fixture: one BrowserHost for the module's browser tests, closed by a
    finalizer once the module is done. ``env``: a function giving the host's environment (default: this one's).
    Skips without a browser (fails under HIL_REQUIRE_BROWSER=1)."""

    @pytest.fixture(scope="module")
    def browser_host(request) -> BrowserHost:
        from tests.dashboard.browser_env import require_browser

        require_browser()
        host = BrowserHost(env=env() if env is not None else dict(os.environ))
        request.addfinalizer(host.close)
        return host

    return browser_host
