"""The line a finished run is told in (hil.core.run_line): its text, reading it back, what the plant node hears of
the controller during a run, and the plant's telemetry telling each run once, the event and stdout alike."""

from __future__ import annotations

import math
import time

import pytest

from hil.contract import load_codec
from hil.core.run_line import RUN_LINE, format_run_line, is_run_line
from hil.core.types import PlantMode
from hil.telemetry import payloads as p
from hil.telemetry.publisher import TelemetrySubscriber
from hil.telemetry.run import RunClient
from hil.telemetry.topics import EVENTS
from plant_svc.core.manoeuvres import get_scenario
from plant_svc.core.plant import Plant
from plant_svc.node import PlantNode
from tests.conftest import scaled

G = 9.81   # the plant's gravity, restated: a peak of mu g reads "mu g"


@pytest.mark.parametrize("kw, expected", [
    (dict(run_id=3, manoeuvre="hdlc", speed_kmh=90 / 3.6 * 3.6, mu=0.85, strategies=(1,), param_versions=(2, 2),
          verdict="passed", cones_struck=0, peak_beta_deg=0.8149, peak_a_y_g=0.6051),
     "run 3 finished: hdlc 90 km/h, mu 0.85, proposed, param version 2: passed; 0 cones struck, "
     "peak |beta| 0.81 deg, peak |a_y| 0.61 g"),
    (dict(run_id=12, manoeuvre="ldlc", speed_kmh=72.5, mu=0.35, strategies=(3,), param_versions=(4, 6),
          verdict="failed: 1 cone strike, spun", cones_struck=1, peak_beta_deg=12.3, peak_a_y_g=0.414),
     "run 12 finished: ldlc 72.5 km/h, mu 0.35, mpc, param version 4-6: failed: 1 cone strike, spun; "
     "1 cone struck, peak |beta| 12.30 deg, peak |a_y| 0.41 g"),
    (dict(run_id=1, manoeuvre="slalom", speed_kmh=250.0, mu=1.2, strategies=(0, 2), param_versions=(0, 0),
          verdict="timed out at 42 % of the course (time budget 6.4 s spent); 2 cone strikes", cones_struck=2,
          peak_beta_deg=95.0, peak_a_y_g=1.05),
     "run 1 finished: slalom 250 km/h, mu 1.2, passive/dyn, param version 0: timed out at 42 % of the course "
     "(time budget 6.4 s spent); 2 cone strikes; 2 cones struck, peak |beta| 95.00 deg, peak |a_y| 1.05 g"),
    (dict(run_id=7, manoeuvre="iso3888_2", speed_kmh=50.0, mu=0.05, strategies=(), param_versions=None,
          verdict="passed", cones_struck=0, peak_beta_deg=math.nan, peak_a_y_g=0.0),
     "run 7 finished: iso3888_2 50 km/h, mu 0.05, –, param version –: passed; 0 cones struck, "
     "peak |beta| – deg, peak |a_y| 0.00 g"),
    (dict(run_id=2, manoeuvre="hdlc", speed_kmh=60.0, mu=0.85, strategies=(6,), param_versions=(65535, 0),
          verdict="passed", cones_struck=0, peak_beta_deg=1.0, peak_a_y_g=0.5),
     "run 2 finished: hdlc 60 km/h, mu 0.85, 6, param version 65535-0: passed; 0 cones struck, "
     "peak |beta| 1.00 deg, peak |a_y| 0.50 g"),
])
def test_the_line_and_reading_it_back(kw, expected):
    line = format_run_line(**kw)
    assert line == expected
    m = RUN_LINE.fullmatch(line)
    assert m is not None and is_run_line(line)
    assert int(m["run"]) == kw["run_id"] and m["manoeuvre"] == kw["manoeuvre"]
    assert m["verdict"] == kw["verdict"] and int(m["cones"]) == kw["cones_struck"]


@pytest.mark.parametrize("line", [
    "READY", "run 3: hdlc at 90 km/h, mu 0.85",   # the run_start event's text
    "run 3 finished: passed",                     # the old run_end text
    '{"cycles": 100, "runs": 2}',
])
def test_other_lines_are_not_run_lines(line):
    assert not is_run_line(line)


def _ctrl_status(codec, strategy: int, version: int, cycle: int):
    return codec.encode("CTRL_STATUS", {"Strategy": strategy, "CtrlMode": 1, "FaultFlags": 0,
                                        "ParamVersion": version, "CycleEcho": cycle % 65536})


def test_the_node_keeps_what_the_controller_said_during_the_run_only():
    codec = load_codec()
    node = PlantNode(Plant(scenario=get_scenario("hdlc"), seed=1), load_codec())
    node.on_frame(*_ctrl_status(codec, 3, 9, 0))     # idle: no run to tell
    assert node.run_strategies == () and node.run_param_versions is None
    node.start(scenario=get_scenario("hdlc"), entry_speed_mps=20.0, noise=False)
    for cycle, (strategy, version) in enumerate([(1, 4), (1, 4), (2, 5), (1, 6), (1, 6)]):
        node.sensor_frames()
        node.on_frame(*_ctrl_status(codec, strategy, version, cycle))
        node.advance()
    assert node.run_strategies == (1, 2) and node.run_param_versions == (4, 6)
    bad_id, bad = _ctrl_status(codec, 3, 99, node.cycle)
    node.on_frame(bad_id, bytes([bad[0] ^ 0xFF]) + bad[1:])   # a CRC error is not heard
    assert node.run_strategies == (1, 2) and node.run_param_versions == (4, 6)
    node.start(scenario=get_scenario("hdlc"), entry_speed_mps=20.0, noise=False)
    assert node.run_strategies == () and node.run_param_versions is None




def _wait(cond, what: str, timeout_s: float = 20.0):
    deadline = time.monotonic() + scaled(timeout_s)
    while not (value := cond()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)
    return value


def test_a_finished_run_is_told_once_in_the_event_and_on_stdout_even_with_a_start_at_its_end(zpair):
    """The run's end is told before the requests of that cycle boundary: a Start queued as the run finished used
    to start the next run at once, and the finished one was never told."""
    from plant_svc.telemetry import PlantTelemetry, RunSettings

    a, b = zpair
    sc = get_scenario("iso3888_2")
    node = PlantNode(Plant(scenario=sc, seed=0), load_codec())
    lines: list[str] = []
    telemetry = PlantTelemetry(a, node, RunSettings(manoeuvre="iso3888_2", speed_mps=30.0, mu=0.85, noise=False,
                                                    loop=False), on_run_end=lines.append)
    events = TelemetrySubscriber(b, EVENTS, service="plant")
    got: list = []

    def probe_seen():   # the subscription reaches the plant's session: nothing published later is missed
        telemetry.publisher.event(p.Severity.DEBUG, "probe", "probe")
        time.sleep(0.05)
        got.extend(r.payload for r in events.drain())
        return any(e.code == "probe" for e in got)

    try:
        _wait(probe_seen, "the events subscription")
        telemetry.start_run()
        codec = load_codec()
        while node.mode is PlantMode.RUNNING:
            telemetry.apply_pending()
            node.sensor_frames()
            node.on_frame(*_ctrl_status(codec, 2, 5, node.cycle))
            node.advance()
        status = node.plant.course_status()   # run 1's, before the Start below resets the plant
        assert RunClient(b, timeout_s=scaled(10)).start("hdlc", speed_mps=20.0).accepted
        telemetry.apply_pending()
        assert node.mode is PlantMode.RUNNING and telemetry.run_id == 2   # the Start was taken too
        telemetry.apply_pending()
        ends = _wait(lambda: [e for e in got + [r.payload for r in events.drain()] if e.code == "run_end"],
                     "the run_end event")
    finally:
        events.close()
        telemetry.close()
    assert len(lines) == 1 and [e.message for e in ends] == lines
    m = RUN_LINE.fullmatch(lines[0])
    assert m is not None, lines
    assert (m["run"], m["manoeuvre"], m["speed_kmh"], m["mu"], m["strategy"], m["param_version"]) == \
        ("1", "iso3888_2", "108", "0.85", "dyn", "5")
    assert int(m["cones"]) == status.cone_strikes and m["verdict"].startswith("passed" if status.passed else
                                                                               ("failed", "timed out"))
    assert m["peak_beta_deg"] == f"{math.degrees(status.max_abs_beta_rad):.2f}"
    assert m["peak_a_y_g"] == f"{status.max_abs_a_y_mps2 / G:.2f}" and status.max_abs_a_y_mps2 > 0.1 * G
