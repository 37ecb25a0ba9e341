"""`hil up` tells each finished run in one line on its stdout, the text of the plant's ``run_end`` event, and
`--quiet` leaves those lines out while the runs go on. The stack is started, tracked and ended by PID as in
test_stack_cleanup; the events come over Zenoh on the stack's own port plan."""

from __future__ import annotations

import re
import signal
import threading
import time

import pytest

from hil.telemetry.publisher import TelemetrySubscriber
from hil.telemetry.session import open_session
from hil.telemetry.topics import EVENTS
from tests.conftest import scaled
from tests.test_stack_cleanup import _up

# A short course at a brisk speed: a run is about 2.7 s, and the plant starts the next 2 s later. No dashboard:
# the terminal is under test, and a viewer would only load the two cores.
COURSE = ("--manoeuvre", "iso3888_2", "--speed", "100", "--mu", "0.85", "--no-dashboard")
# Written here from the README's description, not taken from hil.core.run_line.
RESULT = re.compile(r"run (\d+) finished: (\S+) (\S+) km/h, mu (\S+), (\S+), param version (\S+): (.+); "
                    r"(\d+) cones? struck, peak \|beta\| (\d+\.\d\d) deg, peak \|a_y\| (\d+\.\d\d) g")
RUNS_S = 120.0   # a guard for two runs to finish on a busy machine, not an expectation


@pytest.fixture
def tracked():
    """Each `hil up` started here (test_stack_cleanup.Tracked): SIGKILLed by recorded PID at the end if still there."""
    started: list = []
    yield started
    for t in started:
        t.kill_all()


class _Watch:
    """`hil up`'s stdout from where _up stopped reading, and the plant's run_end events, each wakes `changed`."""

    def __init__(self, t, lines: list[str], monkeypatch, ports: set[int], http: int):
        self.t, self.lines = t, lines
        self.changed = threading.Event()
        self.ends: dict[int, str] = {}
        self.eof = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(min(ports - {http})))   # the stack's Zenoh port plan
        self.session = open_session("recorder")
        self.events = TelemetrySubscriber(self.session, EVENTS, service="plant", on_receive=self.changed.set)

    def _read(self) -> None:
        for raw in self.t.proc.stdout:
            self.lines.append(raw.rstrip("\n"))
            self.changed.set()
        self.eof.set()
        self.changed.set()

    def results(self) -> dict[int, str]:
        return {int(m[1]): line for line in list(self.lines) if (m := RESULT.fullmatch(line))}

    def until(self, cond, what: str):
        deadline = time.monotonic() + scaled(RUNS_S)
        while True:
            for r in self.events.drain():
                if r.payload.code == "run_end":
                    self.ends[int(r.payload.message.split()[1])] = r.payload.message
            if value := cond():
                return value
            assert not self.eof.is_set() and self.t.proc.poll() is None, "hil up ended:\n" + "\n".join(self.lines)
            assert time.monotonic() < deadline, f"no {what} within {scaled(RUNS_S):g} s:\n" + "\n".join(self.lines)
            self.changed.wait(1.0)
            self.changed.clear()

    def stop(self) -> int:
        """Ctrl-C, and every line to the end of its output."""
        self.events.close()
        self.session.close()
        self.t.proc.send_signal(signal.SIGINT)
        rc = self.t.proc.wait(scaled(60))
        assert self.eof.wait(scaled(10)), "hil up's stdout did not end"
        return rc


def _start(tracked, tmp_path, monkeypatch, *extra) -> _Watch:
    t, lines, ports, _ = _up(tracked, tmp_path, *COURSE, *extra)
    http = int(t.proc.args[t.proc.args.index("--port") + 1])
    return _Watch(t, lines, monkeypatch, ports, http)


@pytest.mark.slow
def test_hil_up_prints_each_finished_run_as_its_run_end_event_says(tracked, tmp_path, monkeypatch):
    watch = _start(tracked, tmp_path, monkeypatch, "--strategy", "dyn")
    try:
        # The first run may end before the subscription reaches the plant: two runs told both ways suffice.
        def told_both():
            common = set(watch.ends) & set(watch.results())
            return common if len(common) >= 2 else None

        both = watch.until(told_both, "two runs both on stdout and as run_end events")
    finally:
        rc = watch.stop()
    assert rc == 0, "\n".join(watch.lines)
    results = watch.results()
    for run in both:
        assert results[run] == watch.ends[run]   # the same text: the run, the verdict, every figure
    assert sorted(results) == list(range(1, len(results) + 1)), results   # one line per run, none skipped
    told = [line for line in watch.lines if line.startswith("run ")]
    assert len(told) == len(results), told   # and nothing else that looks like one
    for line in results.values():
        m = RESULT.fullmatch(line)
        run, manoeuvre, speed, mu, strategy, version, verdict, cones = m.groups()[:8]
        assert (manoeuvre, speed, mu, strategy, version) == ("iso3888_2", "100", "0.85", "dyn", "0"), line
        assert verdict == "passed" or verdict.startswith(("failed: ", "timed out at ")), line
        assert verdict != "passed" or cones == "0", line
    assert any(line.startswith("hil up: bus on") for line in watch.lines)


@pytest.mark.slow
def test_hil_up_quiet_prints_no_run_line_while_the_runs_go_on(tracked, tmp_path, monkeypatch):
    watch = _start(tracked, tmp_path, monkeypatch, "--quiet")
    try:
        watch.until(lambda: len(watch.ends) >= 2, "two run_end events")
    finally:
        rc = watch.stop()
    assert rc == 0, "\n".join(watch.lines)
    assert all(RESULT.fullmatch(e) for e in watch.ends.values()), watch.ends
    assert not [line for line in watch.lines if line.startswith("run ")], watch.lines
    assert any(line.startswith("hil up: bus on") for line in watch.lines), watch.lines   # start-up lines still
    assert any(line.endswith("Ctrl-C stops") for line in watch.lines), watch.lines
