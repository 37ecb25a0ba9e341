"""The recorder as a process on a live 100 Hz bus: what it writes equals what an independent reader saw, every
message validates against its schema, a SIGKILL loses at most the last second, a full disk is reported and
leaves a recoverable file."""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hil.recording import format as F
from hil.recording.reader import recover, scan
from tests.recording.reclib import Exchange, Reader, RecorderProcess, align, raw_frames, validate_all

pytestmark = pytest.mark.slow


@pytest.fixture
def bus():
    channel = f"rec-{uuid.uuid4().hex[:8]}"
    ex = Exchange(channel)
    reader = Reader(channel)
    try:
        reader.wait_for(110)  # the exchange runs: 11 frames a cycle
        yield channel, reader, ex
    finally:
        reader.close()
        ex.close()


def test_raw_frames_equal_an_independent_readers_and_every_message_validates(bus, tmp_path):
    channel, reader, _ = bus
    rec = RecorderProcess(channel, tmp_path, "--no-telemetry")
    try:
        reader.wait_for(11 * 150)
        summary = rec.stop()
    finally:
        rec.kill()
    assert summary["files"] == [str(rec.path)] and summary["dropped"] == 0 and summary["error"] == ""
    recorded = [(i, d) for _, i, d in raw_frames(rec.path)]
    seen = [(i, d) for _, i, d in reader.snapshot()]
    start = align(recorded, seen)
    # Same frames, same order, none lost or added between the recording's first and last frame.
    assert seen[start:start + len(recorded)] == recorded
    assert len(recorded) >= 11 * 100
    counts = validate_all(rec.path)
    assert counts[F.RAW_TOPIC] == len(recorded)
    # Every contract frame also has its decoded message, all judged valid by the recorder's own E2E check.
    decoded = sum(n for t, n in counts.items() if t.startswith(F.FRAME_TOPIC_PREFIX) and t != F.RAW_TOPIC)
    assert decoded == len(recorded)


def test_a_sigkill_loses_at_most_the_last_second_and_recover_keeps_the_rest(bus, tmp_path):
    channel, reader, _ = bus
    rng = random.Random(7)
    for attempt in range(5):
        out = tmp_path / f"kill{attempt}"
        rec = RecorderProcess(channel, out, "--no-telemetry")
        try:
            reader.wait_for(11 * 20)
            time.sleep(rng.uniform(1.2, 3.5))  # the kill comes at a random time of the session, by design
            killed_at = time.time()
            rec.kill()
        finally:
            rec.kill()
        assert not scan(rec.path).finished  # no footer: a killed file
        result = recover(rec.path)
        with open(result.output, "rb") as fh:  # mcap's own indexed reader opens the recovered file
            summary = make_reader(fh).get_summary()
        assert summary.statistics.message_count == result.messages
        recovered = raw_frames(result.output)
        assert recovered, f"attempt {attempt}: nothing recovered"
        seen = reader.snapshot()
        pairs = [(i, d) for _, i, d in seen]
        start = align([(i, d) for _, i, d in recovered], pairs)
        older = [(i, d) for t, i, d in seen[start:] if t < killed_at - 1.0]
        # Every frame older than 1 s before the kill is in the recovered file, in order.
        assert [(i, d) for _, i, d in recovered[:len(older)]] == older, f"attempt {attempt}"
        assert len(recovered) >= len(older) > 0


@pytest.fixture
def small_fs(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        if os.environ.get("CI"):
            pytest.fail(f"cannot mount a small tmpfs in CI: {proc.stderr.strip()}")
        pytest.skip(f"cannot mount a small tmpfs here: {proc.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_full_disk_is_reported_the_bus_keeps_running_and_the_file_is_recoverable(bus, small_fs, tmp_path):
    channel, reader, ex = bus
    rec = RecorderProcess(channel, small_fs, "--no-telemetry")
    try:
        deadline = time.monotonic() + 90
        while not any("No space left on device" in line for line in rec.stderr_lines):
            assert rec.proc.poll() is None, f"the recorder died: {rec.stderr_lines[-5:]}"
            assert time.monotonic() < deadline, f"no disk-full report; stderr: {rec.stderr_lines[-5:]}"
            time.sleep(0.05)
        message = next(line for line in rec.stderr_lines if "No space left on device" in line)
        assert str(rec.path) in message and "recover" in message  # which file, and what to do
        reader.wait_for(11 * 20)  # the loop goes on
        assert rec.proc.poll() is None and all(p.poll() is None for p in ex.procs)
        summary = rec.stop(returncode=1)  # the recording failed: said, and the exit code says so too
        assert "No space left on device" in summary["error"]
    finally:
        rec.kill()
    copy = tmp_path / "full.mcap"
    shutil.copyfile(rec.path, copy)
    result = recover(copy)
    assert result.messages > 100
    with open(result.output, "rb") as fh:
        assert make_reader(fh).get_summary().statistics.message_count == result.messages
    assert Path(result.output).stat().st_size > 0
