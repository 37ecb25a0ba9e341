"""`hil replay --to bus`: a recording's frames back on a local bus, as an independent reader sees them.

The recording comes from the in-process closed loop (evaluation.session_sim), replayed fast (speed 20 and
more) so the suite stays short. Only sequences and flags are asserted, never timing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import can
import pytest

from evaluation.runner import RunConfig
from evaluation.session_sim import record_in_process
from hil.bus import BusConfig, open_bus
from hil.recording import format as F
from hil.recording.reader import RecordingReadError, read
from hil.recording.replay_bus import ReplayBusStats, replay_to_bus
from hil.recording.writer import SessionWriter, WriterOptions

ROOT = Path(__file__).resolve().parents[2]
CYCLES = 150
FAST = 20.0
RECV_TIMEOUT_S = 10.0   # per frame, only so a broken replay fails instead of hanging


def frame_key(*, frame_id: int, is_extended: bool, is_rtr: bool, is_error: bool, dlc: int, data: bytes) -> tuple:
    return frame_id, is_extended, is_rtr, is_error, dlc, bytes(data)


def recorded_frames(path: Path) -> list[tuple]:
    out = []
    for m in read(path, topics=[F.RAW_TOPIC]):
        d = m.json()
        out.append(frame_key(frame_id=d["id"], is_extended=d["is_extended"], is_rtr=d["is_rtr"],
                             is_error=d["is_error"], dlc=d["dlc"], data=F.raw_frame_data(d)))
    return out


def received_key(msg: can.Message) -> tuple:
    return frame_key(frame_id=msg.arbitration_id, is_extended=msg.is_extended_id, is_rtr=msg.is_remote_frame,
                     is_error=msg.is_error_frame, dlc=msg.dlc, data=b"" if msg.is_remote_frame else msg.data)


def receive(reader: can.BusABC, n: int) -> list[tuple]:
    """Exactly `n` frames, then check that nothing more is queued (the replay has returned by now)."""
    got = []
    for _ in range(n):
        msg = reader.recv(RECV_TIMEOUT_S)
        assert msg is not None, f"only {len(got)} of {n} frames arrived"
        got.append(received_key(msg))
    assert reader.recv(0.05) is None, "more frames arrived than the replay reports sending"
    return got


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), tmp_path_factory.mktemp("rec"),
                                max_cycles=CYCLES)
    return path


@pytest.fixture(scope="module")
def expected(recording) -> list[tuple]:
    frames = recorded_frames(recording)
    assert len(frames) == CYCLES * 11
    return frames


@pytest.fixture
def channel(tmp_path) -> str:
    return f"replay-{os.getpid()}-{tmp_path.name}"[:60]


@pytest.fixture
def bus_pair(channel):
    """A local bus (broker started here): the replayer's handle and an independent hil_local reader."""
    handle = open_bus(BusConfig(backend="local", channel=channel))
    try:
        reader = can.Bus(interface="hil_local", channel=channel)
        try:
            yield handle.bus, reader
        finally:
            reader.shutdown()
    finally:
        handle.close()


def test_replay_sends_the_recorded_sequence(recording, expected, bus_pair):
    sender, reader = bus_pair
    stats = replay_to_bus(recording, sender, speed=FAST)
    assert isinstance(stats, ReplayBusStats)
    assert stats.frames_sent == len(expected) == stats.frames_per_loop
    assert stats.loops == 1 and not stats.stopped and stats.send_errors == 0 and stats.truncated == ""
    assert receive(reader, len(expected)) == expected
    line = stats.to_json()
    assert "\n" not in line and json.loads(line)["frames_sent"] == len(expected)


def test_extended_rtr_and_error_flags_survive(tmp_path, bus_pair):
    frames = [  # (id, data, extended, rtr, error, dlc)
        (0x120, bytes(range(8)), False, False, False, 8),
        (0x18DAF110, b"\x02\x10\x03", True, False, False, 3),
        (0x7E0, b"", False, True, False, 4),
        (0x1ABCDE, b"", True, True, False, 8),
        (0x004, bytes([0, 0, 0x04, 0, 0, 0, 0, 0]), False, False, True, 8),
        (0x12F, b"", False, False, False, 0),
    ]
    writer = SessionWriter(WriterOptions(directory=tmp_path, prefix="flags"), clock_ns=lambda: 1_000)
    path = writer.open()
    for i, (fid, data, ext, rtr, err, dlc) in enumerate(frames):
        ts = 1_000_000_000 + i * 1_000_000
        writer.write(F.RAW_CHANNEL, ts, F.raw_frame_json(timestamp_ns=ts, frame_id=fid, data=data, is_extended=ext,
                                                         is_rtr=rtr, is_error=err, dlc=dlc))
    writer.close()
    expected = recorded_frames(path)
    assert len(expected) == len(frames)
    sender, reader = bus_pair
    stats = replay_to_bus(path, sender, speed=100.0, progress=True)   # the bar goes to stderr
    assert stats.frames_sent == len(frames)
    assert receive(reader, len(frames)) == expected


def test_loop_sends_the_sequence_once_per_pass(recording, expected, bus_pair):
    sender, reader = bus_pair
    stats = replay_to_bus(recording, sender, speed=FAST, loop=True, max_loops=2)
    assert stats.loops == 2 and stats.frames_sent == 2 * len(expected) and not stats.stopped
    assert receive(reader, 2 * len(expected)) == expected * 2


def test_loop_runs_until_stopped(recording, expected, bus_pair):
    sender, reader = bus_pair
    stop = threading.Event()
    got: list[tuple] = []

    def read_until_two_passes():
        while len(got) < 2 * len(expected):
            msg = reader.recv(RECV_TIMEOUT_S)
            if msg is None:
                break
            got.append(received_key(msg))
        stop.set()

    t = threading.Thread(target=read_until_two_passes, daemon=True)
    t.start()
    try:
        stats = replay_to_bus(recording, sender, speed=FAST, loop=True, stop=stop)
    finally:
        stop.set()
        t.join(RECV_TIMEOUT_S)
    assert stats.stopped and stats.loops >= 2 and stats.send_errors == 0
    assert len(got) == 2 * len(expected)
    got += receive(reader, stats.frames_sent - len(got))
    passes = stats.frames_sent // len(expected) + 1
    assert got == (expected * passes)[:stats.frames_sent]


def test_not_an_mcap_file_is_a_read_error(tmp_path, bus_pair):
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a recording\n")
    sender, reader = bus_pair
    with pytest.raises(RecordingReadError, match="not an MCAP file"):
        replay_to_bus(bad, sender)
    with pytest.raises(RecordingReadError, match="cannot open"):
        replay_to_bus(tmp_path / "missing.mcap", sender)
    assert reader.recv(0.05) is None


def test_recording_without_raw_frames_is_a_read_error(tmp_path, bus_pair):
    writer = SessionWriter(WriterOptions(directory=tmp_path, prefix="nolog"), clock_ns=lambda: 1_000)
    path = writer.open()
    writer.write(F.LOG_CHANNEL, 2_000, F.log_json(time_ns=2_000, level=F.LogLevel.INFO, message="hi", name="t"))
    writer.close()
    sender, _ = bus_pair
    with pytest.raises(RecordingReadError, match="/can/raw"):
        replay_to_bus(path, sender)


def _raw(writer: SessionWriter, ts: int, frame_id: int) -> None:
    data = bytes([frame_id & 0xFF] * 8)
    writer.write(F.RAW_CHANNEL, ts, F.raw_frame_json(timestamp_ns=ts, frame_id=frame_id, data=data))


def test_killed_recording_replays_its_complete_chunks(tmp_path, bus_pair):
    writer = SessionWriter(WriterOptions(directory=tmp_path / "w", prefix="killed"), clock_ns=lambda: 1_000)
    path = writer.open()
    for i in range(20):
        _raw(writer, 1_000_000_000 + i * 1_000_000, 0x100 + i % 10)
        if i % 10 == 9:
            writer.flush()   # one complete chunk per 10 frames, as the recorder's flush does
    on_disk = path.read_bytes()
    for i in range(20, 30):
        _raw(writer, 1_000_000_000 + i * 1_000_000, 0x100)
    writer.flush()
    torn = path.read_bytes()[len(on_disk):]
    writer.close()
    killed = tmp_path / "killed.mcap"
    killed.write_bytes(on_disk + torn[: len(torn) // 2])   # SIGKILL in the middle of the third chunk
    expected = recorded_frames(killed)
    assert len(expected) == 20
    sender, reader = bus_pair
    stats = replay_to_bus(killed, sender, speed=100.0, progress=True)   # no summary: a bar without a total
    assert stats.frames_sent == 20 and stats.truncated
    assert receive(reader, 20) == expected


def test_unchunked_mcap_replays(tmp_path, bus_pair):
    from mcap.writer import Writer

    path = tmp_path / "plain.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh, use_chunking=False)
        w.start()
        sid = w.register_schema(F.RAW_CHANNEL.schema_name, F.SCHEMA_ENCODING, F.RAW_CHANNEL.schema_bytes)
        cid = w.register_channel(F.RAW_TOPIC, F.MESSAGE_ENCODING, sid)
        for i in range(12):
            ts = 5_000_000_000 + i * 500_000
            w.add_message(cid, ts, F.raw_frame_json(timestamp_ns=ts, frame_id=0x120 + i % 3, data=bytes([i] * 8)),
                          ts)
        w.finish()
    expected = recorded_frames(path)
    assert len(expected) == 12
    sender, reader = bus_pair
    assert replay_to_bus(path, sender, speed=100.0).frames_sent == 12
    assert receive(reader, 12) == expected


def test_truncated_recording_without_complete_chunk_is_a_read_error(recording, tmp_path, bus_pair):
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    sender, _ = bus_pair
    with pytest.raises(RecordingReadError, match="/can/raw"):
        replay_to_bus(cut, sender)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil_cli", "replay", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)


def test_cli_replays_onto_the_bus_and_prints_stats(recording, expected, bus_pair, channel):
    _, reader = bus_pair
    out = _cli(str(recording), "--to", "bus", "--bus", "local", "--channel", channel, "--no-autostart-hub",
               "--speed", str(FAST))
    assert out.returncode == 0, out.stderr
    stats = json.loads(out.stdout.strip().splitlines()[-1])
    assert stats["frames_sent"] == len(expected) and stats["loops"] == 1 and stats["speed"] == FAST
    assert {"late_p50_ms", "late_p99_ms", "late_max_ms", "duration_s"} <= stats.keys()
    assert receive(reader, len(expected)) == expected


def test_cli_rejects_a_file_that_is_not_mcap(tmp_path, channel):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x00" * 64)
    out = _cli(str(bad), "--to", "bus", "--bus", "local", "--channel", channel)
    assert out.returncode == 2
    assert "not an MCAP file" in out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""
