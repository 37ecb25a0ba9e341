"""`hil replay --to dashboard`: a recording's telemetry back on Zenoh with its timing, ReplayStatus, and the
replay control (pause, resume, seek, speed). Every wait is for a state (a message, a status), never a time."""

import json
import shutil
import threading
import time
from pathlib import Path

import pytest

from evaluation.runner import RunConfig
from evaluation.session_sim import record_in_process
from hil.recording import format as F
from hil.recording.reader import RecordingReadError, read
from hil.recording.replay_telemetry import RecordingIndex, TelemetryReplayer, replay_to_dashboard, telemetry_target
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.publisher import TelemetrySubscriber
from hil.telemetry.session import ROLES, open_session
from hil.telemetry.session import free_base_port as free_plan
from hil.telemetry.topics import CALIB_LOG, CONTROLLER_STATE, HEALTH, PLANT_STATE, REPLAY_CONTROL, REPLAY_STATUS
from tests.recording.reclib import wait_for

CYCLES = 300


def free_base_port() -> int:
    """A base port whose whole plan (one port per role) is free right now."""
    return free_plan(len(ROLES))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), tmp_path_factory.mktemp("rec"),
                                max_cycles=CYCLES)
    return path


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory):
    """The whole HDLC at 80 km/h: four chunks (the in-process recorder never flushes early)."""
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), tmp_path_factory.mktemp("long"))
    return path


def torn_copy(source: Path, directory: Path) -> Path:
    """``source`` cut inside its last chunk, as a killed recorder leaves a file: no footer, no summary."""
    idx = RecordingIndex(source)
    cut_at = idx.chunks[-1].offset + 100
    idx.close()
    torn = directory / "torn.mcap"
    torn.write_bytes(source.read_bytes()[:cut_at])
    return torn


@pytest.fixture(scope="module")
def recorded_states(recording):
    """The recorded plant states, in file order, as payload dicts without timestamp_ns."""
    out = []
    for m in read(recording, topics=["/hil/plant/state"]):
        d = F.payload_dict(F.payload_from_json(m.data, p.PlantState))
        d.pop("timestamp_ns")
        out.append(d)
    return out


@pytest.fixture
def mesh(monkeypatch):
    """A private port plan: the viewer listens as the dashboard would, the replayer connects as `replay`."""
    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(free_base_port()))
    viewer = open_session("dashboard")
    replay = open_session("replay")  # not a role of the plan: listens nowhere, connects to every role
    yield viewer, replay
    replay.close()
    viewer.close()



class Player:
    """A replay in a thread; ``result`` holds its ReplayStats (or the exception) once it ended."""

    def __init__(self, path, session, **kw):
        self.stop = threading.Event()
        self.result = None
        self.thread = threading.Thread(target=self._run, args=(path, session), kwargs=kw, daemon=True)
        self.thread.start()

    def _run(self, path, session, **kw):
        try:
            self.result = replay_to_dashboard(path, session, stop=self.stop, **kw)
        except Exception as exc:
            self.result = exc

    def close(self):
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive()


class Statuses:
    def __init__(self, session):
        self.sub = TelemetrySubscriber(session, REPLAY_STATUS)
        self.seen: list[p.ReplayStatus] = []

    def next(self, n=1, what="status") -> list[p.ReplayStatus]:
        """Wait for ``n`` more status messages and return them."""
        start = len(self.seen)

        def got():
            self.seen.extend(r.payload for r in self.sub.drain())
            return len(self.seen) >= start + n

        wait_for(got, what=what)
        return self.seen[start:start + n]

    def until(self, pred, what="status") -> p.ReplayStatus:
        """Wait for a status (seen before or arriving) that satisfies ``pred``."""
        def got():
            self.seen.extend(r.payload for r in self.sub.drain())
            return next((s for s in self.seen if pred(s)), None)

        return wait_for(got, what=what)


def control(session, action, **kw) -> p.ReplayReply:
    return rpc.call(session, REPLAY_CONTROL, p.ReplayRequest(timestamp_ns=time.monotonic_ns(), action=action, **kw),
                    timeout_s=5.0)


def as_recorded(state: p.PlantState) -> dict:
    d = F.payload_dict(state)
    d.pop("timestamp_ns")
    return d


def test_replays_the_plant_states_in_order_with_their_values_and_fresh_timestamps(mesh, recording,
                                                                                     recorded_states):
    viewer, replay = mesh
    plant = TelemetrySubscriber(viewer, PLANT_STATE, capacity=4 * CYCLES)
    ctrl = TelemetrySubscriber(viewer, CONTROLLER_STATE, capacity=4 * CYCLES)
    status = Statuses(viewer)
    player = Player(recording, replay, speed=2.0, start_paused=True)
    try:
        first = status.next(what="the first ReplayStatus")[0]  # the mesh is connected once it arrives
        assert first.paused and first.position_s == 0.0 and first.messages == 0
        assert plant.drain() == []  # paused from the start: nothing published
        reply = control(viewer, p.ReplayAction.RESUME)
        assert reply.accepted and not reply.status.paused
        wait_for(lambda: player.result is not None, what="the end of the replay")
    finally:
        player.close()
    stats = player.result
    assert not isinstance(stats, Exception), stats
    got = plant.drain()
    assert stats.finished and stats.decode_errors == 0 and stats.loops == 0
    # The recorded states, in order and with the recorded values. State topics are CongestionControl.DROP by
    # design (topics.py), and the replay skips state samples it is too late for (counted): on an idle machine
    # all 300 arrive, on a starved one (the browser tests beside it) a few may not.
    assert len(got) <= CYCLES and len(got) >= 0.8 * (CYCLES - stats.skipped), (len(got), stats)
    index = {d["cycle"]: d for d in recorded_states}
    cycles = [r.payload.cycle for r in got]
    assert cycles == sorted(set(cycles))
    for r in got:
        assert as_recorded(r.payload) == index[r.payload.cycle]
        # timestamp_ns is the replayer's monotonic clock at publish: a real lag on this machine
        assert 0 <= r.receive_ns - r.payload.timestamp_ns < 5_000_000_000
    assert len(got) + len(ctrl.drain()) <= 2 * CYCLES - stats.skipped
    assert stats.messages >= 2 * CYCLES + 1 - stats.skipped  # + RunInfo
    last = status.until(lambda s: s.finished, what="the final status")
    times = [m.log_time_ns for m in read(recording)]
    assert last.duration_s == pytest.approx((max(times) - min(times)) / 1e9)
    assert last.position_s == last.duration_s == pytest.approx(stats.duration_s)
    line = json.loads(stats.to_json())
    assert line["messages"] == stats.messages and line["loops"] == 0 and line["duration_s"] == stats.duration_s


def test_pause_stops_the_flow_resume_continues_seek_moves_and_speed_changes(mesh, recording):
    viewer, replay = mesh
    plant = TelemetrySubscriber(viewer, PLANT_STATE, capacity=4 * CYCLES)
    status = Statuses(viewer)
    player = Player(recording, replay, speed=1.0, loop=True)
    try:
        status.next(what="the first ReplayStatus")
        wait_for(lambda: len(plant.drain()) > 0, what="the first plant state")
        duration = status.next()[0].duration_s
        assert duration == pytest.approx((CYCLES - 1) * 0.01, abs=0.01)

        # Pause: the status says so, the position stands still and nothing more is published.
        reply = control(viewer, p.ReplayAction.PAUSE)
        assert reply.accepted and reply.status.paused
        status.next(3)  # whatever was in flight at the pause has arrived
        plant.drain()
        held = status.next(4, what="statuses while paused")
        assert all(s.paused for s in held)
        assert len({s.position_s for s in held}) == 1 and held[0].position_s == pytest.approx(reply.status.position_s)
        assert len({s.messages for s in held}) == 1
        assert plant.drain() == []

        # Seek while paused: the position moves, and each state's sample just before it is shown.
        reply = control(viewer, p.ReplayAction.SEEK, position_s=1.0)
        assert reply.accepted and reply.status.position_s == pytest.approx(1.0) and reply.status.paused
        preview = wait_for(lambda: plant.drain(), what="the preview sample after the seek")
        # States are logged 0.5 ms into their 10 ms cycle; the last one before 1.000 s is cycle 99.
        assert [r.payload.cycle for r in preview] == [99]
        assert all(s.position_s == pytest.approx(1.0) for s in status.next(2))

        # Resume: the flow continues from the position sought.
        reply = control(viewer, p.ReplayAction.RESUME)
        assert reply.accepted and not reply.status.paused
        after = wait_for(lambda: plant.drain(), what="plant states after resume")
        assert 100 <= after[0].payload.cycle < 105  # 100 unless DROP lost it (the pause was well before 1 s)
        moving = status.next(3)
        assert moving[-1].position_s > 1.0 and not moving[-1].paused

        # Speed.
        reply = control(viewer, p.ReplayAction.SPEED, speed=4.0)
        assert reply.accepted and reply.status.speed == 4.0
        assert status.next(2)[-1].speed == 4.0
        refused = control(viewer, p.ReplayAction.SPEED, speed=0.0)
        assert not refused.accepted and "speed" in refused.reason and refused.status.speed == 4.0
        refused = control(viewer, p.ReplayAction.SEEK, position_s=float("nan"))
        assert not refused.accepted

        # A seek beyond the end is clamped; with --loop the replay then starts again from the beginning.
        reply = control(viewer, p.ReplayAction.SEEK, position_s=duration + 100.0)
        assert reply.accepted and "clamped" in reply.reason and reply.status.position_s == pytest.approx(duration)
        wait_for(lambda: any(r.payload.cycle < 50 for r in plant.drain()), what="the second pass")
        assert control(viewer, p.ReplayAction.STATUS).status.duration_s == pytest.approx(duration)
    finally:
        player.close()
    assert player.result.loops >= 1 and not player.result.finished


def test_a_killed_recording_plays_its_complete_chunks(tmp_path, long_recording):
    full = RecordingIndex(long_recording)
    n_chunks = len(full.chunks)
    assert full.finished and not full.truncated and n_chunks >= 4
    full.close()
    idx = RecordingIndex(torn_copy(long_recording, tmp_path))
    try:
        assert not idx.finished and "incomplete" in idx.truncated
        assert len(idx.chunks) == n_chunks - 1
        # No summary: the channel records come from inside the chunks as they are read.
        assert not any(telemetry_target(t) for t in idx.channels.values())
        msgs = [m for i in range(len(idx.chunks)) for m in idx.messages(i)]
        assert any(telemetry_target(t) for t in idx.channels.values())
        assert len(msgs) == sum(1 for m in read(idx.path))
    finally:
        idx.close()


def test_seek_into_a_file_without_summary_finds_channels_defined_earlier(mesh, tmp_path, long_recording):
    viewer, replay = mesh
    torn = torn_copy(long_recording, tmp_path)
    plant = TelemetrySubscriber(viewer, PLANT_STATE)
    status = Statuses(viewer)
    player = TelemetryReplayer(torn, replay, start_paused=True)
    assert len(player.index.chunks) >= 3
    stop = threading.Event()
    thread = threading.Thread(target=player.run, args=(stop,), daemon=True)
    thread.start()
    try:
        status.next(what="the first ReplayStatus")
        # Into the last chunk: the plant-state channel is defined only in chunk 0, which playing never read.
        target = player.index.duration_ns / 1e9 - 0.2
        assert player.index.chunk_at(player.index.start_ns + int(target * 1e9)) >= 2
        reply = control(viewer, p.ReplayAction.SEEK, position_s=target)
        assert reply.accepted and reply.status.position_s == pytest.approx(target)
        preview = wait_for(lambda: plant.drain(), what="the preview after a seek into the last chunk")
        assert preview[-1].payload.t_ns / 1e9 == pytest.approx(target, abs=0.02)
        assert player.status().paused
    finally:
        stop.set()
        thread.join(10)
    assert player.stats.truncated and not player.stats.finished


def test_a_corrupt_chunk_ends_the_replay_there(mesh, tmp_path, long_recording):
    viewer, replay = mesh
    idx = RecordingIndex(long_recording)
    second = idx.chunks[1]
    boundary_ns = second.start_ns - idx.start_ns
    idx.close()
    data = bytearray(long_recording.read_bytes())
    data[second.offset + 9 + 8 + 8 + 8 + 4 + 4 + len("zstd") + 8 + 100] ^= 0xFF  # inside the compressed records
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    plant = TelemetrySubscriber(viewer, PLANT_STATE, capacity=4096)
    status = Statuses(viewer)
    player = Player(bad, replay, speed=20.0, start_paused=True)
    try:
        status.next(what="the first ReplayStatus")
        control(viewer, p.ReplayAction.RESUME)
        wait_for(lambda: player.result is not None, what="the end of the replay")
    finally:
        player.close()
    stats = player.result
    assert stats.finished and "chunk 1 unreadable" in stats.truncated
    assert stats.duration_s * 1e9 < boundary_ns
    got = [r.payload.t_ns for r in plant.drain()]
    assert got and max(got) < boundary_ns


def test_channel_topics_map_to_the_recorded_topic_table():
    assert telemetry_target("/hil/plant/state") == (PLANT_STATE, "hil/plant/state")
    assert telemetry_target("/hil/recorder/health") == (HEALTH, "hil/recorder/health")
    assert telemetry_target(F.CALIBRATION_TOPIC) == (CALIB_LOG, "hil/controller/calib/log")
    for other in ("/can/raw", "/can/STEER_CMD", "/log", "/hil/replay/status", "/hil/a b/health", "/hil//health"):
        assert telemetry_target(other) is None, other


def test_a_bad_file_raises_recording_read_error(tmp_path, mesh, recording):
    _, replay = mesh
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    with pytest.raises(RecordingReadError, match="not an MCAP"):
        replay_to_dashboard(text, replay)
    with pytest.raises(RecordingReadError, match="cannot open"):
        replay_to_dashboard(tmp_path / "missing.mcap", replay)
    with pytest.raises(ValueError, match="speed"):
        replay_to_dashboard(recording, replay, speed=0.0)


def test_a_recording_without_telemetry_is_refused(tmp_path, mesh):
    from hil.recording.writer import SessionWriter, WriterOptions

    _, replay = mesh
    w = SessionWriter(WriterOptions(directory=tmp_path, prefix="bus"))
    w.open()
    for k in range(10):
        w.write(F.RAW_CHANNEL, 1_000_000_000 + k, F.raw_frame_json(timestamp_ns=k, frame_id=0x100, data=bytes(8)))
    path = w.close()
    with pytest.raises(RecordingReadError, match="no telemetry"):
        replay_to_dashboard(path, replay)


def test_cli_replays_to_the_dashboard(tmp_path, recording, monkeypatch):
    """`hil replay FILE --to dashboard` runs to the end and prints its stats line."""
    import subprocess
    import sys

    from tests.conftest import ROOT

    monkeypatch.setenv("HIL_ZENOH_BASE_PORT", str(free_base_port()))
    viewer = open_session("dashboard")
    try:
        plant = TelemetrySubscriber(viewer, PLANT_STATE, capacity=4 * CYCLES)
        copy = tmp_path / "copy.mcap"
        shutil.copy(recording, copy)
        out = subprocess.run([sys.executable, "-m", "hil_cli", "replay", str(copy), "--to", "dashboard", "--speed",
                              "20"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        stats = json.loads(out.stdout.strip().splitlines()[-1])
        assert stats["finished"] and stats["messages"] > 0 and Path(stats["path"]) == copy.resolve()
        # The replay may start before its connection to this session is up: only what arrived is checked.
        cycles = [r.payload.cycle for r in plant.drain()]
        assert cycles == sorted(set(cycles))
        bad = subprocess.run([sys.executable, "-m", "hil_cli", "replay", str(tmp_path / "nope.mcap"), "--to",
                              "dashboard"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "no such file" in bad.stderr
    finally:
        viewer.close()
