"""The dashboard's Record panel and replay mode.

In process (no browser): a replay's status shows the REPLAY marker and the timeline, which seeks, pauses and
changes speed through ``hil/replay/control``; the marker goes when the replay stops; the Record panel says "no
recorder" until one publishes, then starts, marks and stops it.

In the browser (the module's browser host runs ``scenario``, see tests/dashboard/browser_host.py): the dashboard
alone (``python -m dashboard``), a replayer on a session_sim recording and then ``hil record --paused`` as their
own processes or threads, and a page in the host's headless Chromium. Every wait is for a state on the page or in
the replayer, never a fixed time; a step is tried again only after that state is read again (dashlib.act_until).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from hil.supervise import free_port
from tests.conftest import ROOT, stop_process
from tests.dashboard.dashlib import act_until, browser_host_fixture, choose_option, click, ms, wait_for, wait_until

browser_host = browser_host_fixture()

ZENOH_ROLES = 4  # plant, controller, dashboard, recorder: the port plan's size


def free_base_port() -> int:
    """A base port whose whole Zenoh plan is free right now (others run tests in parallel)."""
    from hil.telemetry.session import free_base_port as free

    return free(ZENOH_ROLES)


def make_recording(directory, cycles=400) -> Path:
    from evaluation.runner import RunConfig
    from evaluation.session_sim import record_in_process

    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), directory, max_cycles=cycles)
    return path


class ReplayThread:
    def __init__(self, path, session, **kw):
        from hil.recording.replay_telemetry import TelemetryReplayer

        self.player = TelemetryReplayer(path, session, **kw)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.player.run, args=(self.stop,), daemon=True)
        self.thread.start()

    def close(self):
        self.stop.set()
        self.thread.join(10)


# --- model (no viser, no zenoh) ----------------------------------------------------------------------------


def test_model_replay_and_recorder_freshness():
    from dashboard.model import RECORDER_FRESH_S, REPLAY_FRESH_S, DashboardModel, assess, fmt_bytes, fmt_clock
    from hil.telemetry import payloads as p

    m = DashboardModel()
    t0 = 100_000_000_000
    assert m.replay(t0) is None and m.recorder(t0) is None
    st = p.ReplayStatus(timestamp_ns=0, path="/x/a.mcap", position_s=1.0, duration_s=9.0, speed=1.0, paused=True,
                        finished=False, messages=3)
    m.ingest_replay(st, t0)
    assert m.replay(t0 + int(REPLAY_FRESH_S * 1e9)) == st
    assert m.replay(t0 + int(REPLAY_FRESH_S * 1e9) + 1) is None
    rec = p.RecorderStatus(timestamp_ns=0, recording=True, path="/r/h.mcap", size_bytes=1, duration_s=1.0,
                           messages=1, dropped=0, error="")
    m.ingest_recorder(rec, t0)
    assert m.recorder(t0 + int(RECORDER_FRESH_S * 1e9)) == rec and m.recorder(t0 + int(4e9)) is None
    # A paused replay stops the recorded health: not a dead service while the replay runs, one after it.
    health = p.Health(timestamp_ns=0, service="plant", window_s=1.0, cycle=1, period_mean_us=10_000.0,
                      period_jitter_us=100.0, period_max_us=10_500.0, late_cycles=0, overruns=0, latency_us=500.0,
                      bus_load_pct=30.0, frames_rx_per_s=800.0, frames_tx_per_s=800.0, e2e_errors=0, timeouts=0)
    m.ingest_health(health, t0 - int(5e9))
    assert assess(m, t0) == []
    assert "no health" in assess(m, t0 + int(2e9))[0].what
    assert fmt_bytes(0) == "0 B" and fmt_bytes(2_500_000) == "2.5 MB"
    assert fmt_clock(61.25) == "1:01.2" and fmt_clock(3725) == "1:02:05"


# --- in process ------------------------------------------------------------------------------------------


@pytest.fixture
def dashboard(monkeypatch, tmp_path):
    import viser

    from dashboard.app import Dashboard
    from hil.telemetry.session import open_session

    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(free_base_port()))
    session = open_session("dashboard")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    dash = Dashboard(server, session, control_timeout_s=1.0).start()
    yield dash
    dash.close()
    server.stop()
    session.close()


def test_replay_mode_marks_the_dashboard_and_its_timeline_drives_the_replay(dashboard, tmp_path):
    from hil.telemetry import payloads as p
    from hil.telemetry.session import open_session

    dash = dashboard
    path = make_recording(tmp_path, cycles=300)
    assert not dash.replay_banner.visible and not dash.replay_folder.visible and not dash.replay_label.visible
    session = open_session("replay")
    replay = ReplayThread(path, session, loop=True)
    try:
        wait_for(lambda: dash.replay_banner.visible, what="the replay marker")
        assert dash.replay_folder.visible and dash.replay_label.visible
        assert f"REPLAY — {path.name}" in dash.replay_banner.content
        wait_for(lambda: "not live" in dash.status_html.content, what="the status line's replay note")
        assert dash.replay_timeline.max == pytest.approx(replay.player.index.duration_ns / 1e9, abs=0.1)
        wait_for(lambda: dash.model.plant is not None, what="a replayed plant state")

        reply = dash.replay_control(p.ReplayAction.PAUSE)
        assert reply.accepted and replay.player.status().paused
        wait_for(lambda: 'data-paused="true"' in dash.replay_banner.content, what="paused on the marker")
        dash.seek_replay(1.5)  # as a drag on the timeline does
        wait_for(lambda: abs(replay.player.status().position_s - 1.5) < 1e-6, what="the seek")
        wait_for(lambda: dash.model.plant.cycle == 149, what="the moment sought, shown while paused")
        for target in (0.5, 0.7, 0.9):  # a drag: only the latest position has to arrive
            dash.seek_replay(target)
        wait_for(lambda: abs(replay.player.status().position_s - 0.9) < 1e-6, what="the last seek of a drag")
        assert dash.replay_control(p.ReplayAction.SPEED, speed=2.0).status.speed == 2.0
        wait_for(lambda: dash.replay_speed.value == "2", what="the speed choice following the replay")
        assert not dash.replay_control(p.ReplayAction.RESUME).status.paused
        wait_for(lambda: not replay.player.status().paused and replay.player.status().position_s > 0.9,
                 what="playing again")
    finally:
        replay.close()
        session.close()
    wait_for(lambda: not dash.replay_banner.visible, what="the marker to go")
    assert not dash.replay_folder.visible and not dash.replay_label.visible
    wait_for(lambda: "not live" not in dash.status_html.content, what="the status line without the replay note")


def test_record_panel_without_and_with_a_recorder(dashboard, tmp_path):
    from hil.recording.reader import read
    from hil.recording.recorder import Recorder
    from hil.recording.writer import WriterOptions
    from hil.telemetry import payloads as p
    from hil.telemetry.session import open_session

    dash = dashboard
    assert "no recorder" in dash.rec_status.content
    assert dash.recorder_control(p.RecorderAction.START) is None
    assert "no recorder answered" in dash.rec_reply.content

    session = open_session("recorder")
    recorder = Recorder(bus=None, session=session, options=WriterOptions(directory=tmp_path / "rec"))
    stop = threading.Event()
    ready = threading.Event()
    thread = threading.Thread(target=recorder.run, args=(stop,), kwargs={"record": False, "on_ready": ready.set},
                              daemon=True)
    thread.start()
    try:
        ready.wait(20)
        wait_for(lambda: "data-state='idle'" in dash.rec_status.content, what="the recorder's status")
        reply = wait_for(lambda: dash.recorder_control(p.RecorderAction.START), what="Start accepted")
        assert reply.accepted and reply.status.recording
        name = Path(reply.status.path).name
        wait_for(lambda: "data-state='recording'" in dash.rec_status.content, what="REC on the panel")
        assert name in dash.rec_status.content and "● REC" in dash.rec_status.content
        assert dash.recorder_control(p.RecorderAction.MARKER, "first lane change").accepted
        assert "Marker: done" in dash.rec_reply.content
        reply = dash.recorder_control(p.RecorderAction.STOP)
        assert reply.accepted and not reply.status.recording
        wait_for(lambda: "data-state='idle'" in dash.rec_status.content, what="idle again")
        refused = dash.recorder_control(p.RecorderAction.MARKER, "too late")
        assert not refused.accepted and "refused" in dash.rec_reply.content
    finally:
        stop.set()
        thread.join(10)
        session.close()
    logs = [m.json()["message"] for m in read(tmp_path / "rec" / name, topics=["/log"])]
    assert any("first lane change" in m for m in logs), logs
    wait_for(lambda: "no recorder" in dash.rec_status.content, timeout_s=30, what="no recorder again")


# --- browser -----------------------------------------------------------------------------------------------


def messages_shown(text: str) -> int:
    import re

    m = re.search(r"(\d+) messages", text)
    return int(m.group(1)) if m else 0


@pytest.mark.slow
@pytest.mark.browser
def test_browser_shows_replay_and_drives_the_recorder(browser_host, tmp_path):
    res = browser_host.run("tests.dashboard.test_record_replay_browser:scenario", out_dir=str(tmp_path),
                           timeout_s=420)
    assert res["replay_marker"].startswith("REPLAY — " + res["recording"])
    assert res["overlay"].startswith("REPLAY — " + res["recording"]) and 0 <= res["overlay_top_px"] < 50
    assert "no recorder" in res["no_recorder_text"]
    assert res["idle_text"].startswith("not recording")
    assert "● REC" in res["recording_text"] and res["recorded_file"] in res["recording_text"]
    assert "Marker: done" in res["marker_reply"]
    assert res["paused"] and res["sought_position_s"] == 0.0 and res["speed"] == 2.0 and res["resumed"]
    assert res["marker_gone"]
    assert res["recorder_files"] == [res["recorded_path"]]
    assert any("browser marker" in m for m in res["recorded_log"]), res["recorded_log"]
    assert res["recorded_plant_states"] > 0  # the recorder recorded what the replay published
    assert res["dashboard_returncode"] == 0
    assert os.path.getsize(res["screenshot"]) > 20_000


def scenario(host, out_dir: str) -> dict:
    """Run by the browser host, inside ``unshare -n``. Returns the observations; ``errors`` lists what went wrong."""
    from hil.recording.reader import read
    from hil.telemetry.session import open_session

    out: dict = {"errors": []}
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(free_base_port()))
    os.environ["HIL_ZENOH_BASE_PORT"] = env["HIL_ZENOH_BASE_PORT"]
    recording = make_recording(Path(out_dir) / "source", cycles=400)
    out["recording"] = recording.name
    http = free_port()
    procs: list[subprocess.Popen] = []

    def start(args: list[str], ready: str) -> tuple[subprocess.Popen, list[str]]:
        proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, env=env)
        procs.append(proc)
        lines: list[str] = []
        threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True).start()
        if not wait_until(lambda: any(ready in x for x in lines) or proc.poll() is not None, 90) or \
                not any(ready in x for x in lines):
            raise RuntimeError(f"{args} did not come up:\n" + "".join(lines[-30:]))
        return proc, lines

    def stop(proc: subprocess.Popen) -> int:
        return stop_process(proc, signal.SIGINT, 30)

    def check(what: str, ok: bool) -> bool:
        if not ok:
            out["errors"].append(what)
        return ok

    outputs: dict[str, list[str]] = {}

    def context() -> None:
        """What a failed step needs to be explained: the replay's state and the services' last lines."""
        out["context"] = {name: "".join(lines[-15:]) for name, lines in outputs.items()}
        if replay is not None:
            out["context"]["replay"] = repr(replay.player.status())

    session = None
    replay = None
    try:
        dash, outputs["dashboard"] = start(["-m", "dashboard", "--port", str(http), "--frame-hz", "10"],
                                           "dashboard on http")
        session = open_session("replay")
        replay = ReplayThread(recording, session, loop=True)
        page = host.new_page()
        page.goto(f"http://127.0.0.1:{http}/", wait_until="domcontentloaded")
        page.wait_for_selector("canvas", timeout=ms(60))
        marker = page.locator(f"#hil-replay[data-file='{recording.name}']")
        marker.wait_for(state="visible", timeout=ms(60))
        out["replay_marker"] = marker.inner_text().strip()
        overlay = page.locator("#hil-replay-overlay")
        out["overlay"] = overlay.inner_text().strip()
        # Fixed at the top of the window, over the 3D view. (Asked of the DOM directly: Playwright's
        # bounding_box() and locator.evaluate() come back empty for this position:fixed element.)
        out["overlay_top_px"] = page.evaluate(
            "() => { const e = document.querySelector('#hil-replay-overlay'); const r = e.getBoundingClientRect();"
            " return r.width > 0 ? r.top : null; }")

        # Record panel: nobody records yet.
        click(page.get_by_role("tab", name="Record"))
        status = page.locator("#hil-recorder")
        page.locator("#hil-recorder[data-state='none']").wait_for(state="visible", timeout=ms(20))
        out["no_recorder_text"] = status.inner_text().strip()
        rec_dir = Path(out_dir) / "recordings"
        recorder, rec_lines = start(["-m", "hil_cli", "record", "--bus", "local", "--channel",
                                     f"replaytest{os.getpid()}", "--out", str(rec_dir), "--paused"],
                                    "READY paused")
        outputs["recorder"] = rec_lines
        page.locator("#hil-recorder[data-state='idle']").wait_for(state="visible", timeout=ms(30))
        out["idle_text"] = status.inner_text().strip()
        act_until(lambda: click(page.get_by_role("button", name="Start recording")),
                  page.locator("#hil-recorder[data-state='recording']"), what="recording")
        out["recording_text"] = status.inner_text().strip()
        out["recorded_file"] = page.locator("#hil-recorder").get_attribute("data-file")
        # viser 1.1's text input does not carry the handle's uuid that its label points at: find it by position.
        field = page.locator("label", has_text="Marker comment").locator("xpath=following::input[1]")
        field.fill("browser marker")
        field.press("Enter")
        reply = page.locator("#hil-recorder-reply[data-accepted='true']")
        act_until(lambda: click(page.get_by_role("button", name="Marker", exact=True)), reply,
                  what="the marker accepted")
        out["marker_reply"] = reply.inner_text().strip()
        # The recorder records what the replay publishes (200 states/s; its own /log lines are a few): wait
        # until it has written some, then stop. The replayer's session finds the recorder started after it
        # when it next retries its connect endpoint.
        check("recorder wrote telemetry", wait_until(lambda: messages_shown(status.inner_text()) > 100, 60))
        act_until(lambda: click(page.get_by_role("button", name="Stop recording")),
                  page.locator("#hil-recorder[data-state='idle']"), what="recording stopped")

        # Replay controls.
        player = replay.player
        act_until(lambda: click(page.get_by_role("button", name="Pause", exact=True)), lambda: player.status().paused,
                  what="the replay paused")
        out["paused"] = player.status().paused
        page.locator("#hil-replay[data-paused='true']").wait_for(state="visible", timeout=ms(20))
        slider = page.get_by_role("slider").first

        def press(key: str) -> None:
            slider.focus()
            slider.press(key)

        # The replay loops: paused in a new pass's first 50 ms, the timeline already shows 0 (its step is 0.1 s)
        # and Home would move nothing. One step on first, to a position the player then reports.
        before = slider.get_attribute("aria-valuenow")
        key = "ArrowLeft" if before == slider.get_attribute("aria-valuemax") else "ArrowRight"
        act_until(lambda: press(key), lambda: slider.get_attribute("aria-valuenow") != before,
                  what="the timeline stepped on")
        stepped = min(float(slider.get_attribute("aria-valuenow")), player.status().duration_s)
        check("seek a step on", wait_until(lambda: abs(player.status().position_s - stepped) < 1e-6, 20))

        def home() -> None:  # to the start of the timeline: a seek to 0
            press("Home")

        act_until(home, lambda: slider.get_attribute("aria-valuenow") == "0", what="the timeline at 0 on the page")
        check("seek to 0", wait_until(lambda: player.status().position_s == 0.0, 20))
        out["sought_position_s"] = player.status().position_s
        # The page's choice is retried until the page shows it; from there it is the dashboard's to deliver.
        speed = page.get_by_label("Speed [x]")
        choose_option(page, "Speed [x]", "2", lambda: speed.input_value() == "2", what="speed 2 chosen on the page")
        check("speed 2", wait_until(lambda: player.status().speed == 2.0, 20))
        out["speed"] = player.status().speed
        act_until(lambda: click(page.get_by_role("button", name="Play", exact=True)),
                  lambda: not player.status().paused, what="the replay resumed")
        out["resumed"] = not player.status().paused
        page.locator("#hil-replay[data-paused='false']").wait_for(state="visible", timeout=ms(20))
        shot = str(Path(out_dir) / "record-replay.png")
        page.screenshot(path=shot)
        out["screenshot"] = shot

        # The replay ends: the marker goes.
        replay.close()
        out["marker_gone"] = check("marker gone", wait_until(lambda: marker.count() == 0 or
                                                            not marker.is_visible(), 20))
        rec_rc = stop(recorder)
        summary = json.loads(next(x for x in reversed(rec_lines) if x.startswith("{")))
        out["recorder_files"] = summary["files"]
        out["recorded_path"] = str(rec_dir / out["recorded_file"])
        check(f"recorder exit {rec_rc}", rec_rc == 0)
        out["recorded_log"] = [m.json()["message"] for m in read(out["recorded_path"], topics=["/log"])]
        out["recorded_plant_states"] = sum(1 for _ in read(out["recorded_path"], topics=["/hil/plant/state"]))
        out["dashboard_returncode"] = stop(dash)
    except Exception as exc:
        out["errors"].append(f"{type(exc).__name__}: {exc}")
    finally:
        if out["errors"]:
            context()
        if replay is not None:
            replay.close()
        if session is not None:
            session.close()
        for proc in procs:
            stop(proc)
    return out
