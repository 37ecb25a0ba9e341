"""`hil export`: raw frames round-trip through python-can's readers (and can-utils' log2asc), decoded signals
as one table (CSV, Parquet), and clear errors that leave nothing behind. MF4: test_export_mf4.py."""

from __future__ import annotations

import base64
import csv
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from evaluation.runner import RunConfig
from evaluation.session_sim import record_in_process
from hil.contract import load_codec
from hil.recording import export as X
from hil.recording import format as F
from hil.recording.reader import read
from hil_cli.main import main
from tests.recording.reclib import assert_same_frames

ROOT = Path(__file__).resolve().parents[2]
CYCLES = 150


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), tmp_path_factory.mktemp("rec"),
                                max_cycles=CYCLES)
    return path


@pytest.fixture(scope="module")
def frames(recording) -> list[dict]:
    return [m.json() for m in read(recording, topics=[F.RAW_TOPIC])]


@pytest.fixture(scope="module")
def decoded(recording) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for m in read(recording):
        if m.topic.startswith(F.FRAME_TOPIC_PREFIX) and m.topic != F.RAW_TOPIC:
            out.setdefault(m.topic[len(F.FRAME_TOPIC_PREFIX):], []).append(m.json())
    return out


def _export(capsys, *argv) -> tuple[int, str, str]:
    rc = main(["export", *map(str, argv)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# --- the scanner ------------------------------------------------------------------------------------------


def test_scanner_yields_what_the_reader_reads(recording, tmp_path):
    whole = list(read(recording))
    scan = X._Scan(recording)
    assert list(scan) == whole
    assert scan.finished and not scan.truncated
    assert scan.t0_ns == whole[0].log_time_ns
    assert set(scan.attachments) == {F.DBC_ATTACHMENT}
    # a window and a topic: the reader's messages of that topic in it (t0 is still the file's first message)
    t0 = whole[0].log_time_ns
    scan = X._Scan(recording, topics=F.RAW_TOPIC.__eq__, window=(0.5, 1.0))
    assert list(scan) == [m for m in whole if m.topic == F.RAW_TOPIC
                          and t0 + 500_000_000 <= m.log_time_ns <= t0 + 1_000_000_000]
    assert scan.t0_ns == t0
    # a killed recording (no footer, a torn chunk): the same messages as the reader finds
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[: recording.stat().st_size * 2 // 3])
    torn = list(read(cut))
    scan = X._Scan(cut)
    assert list(scan) == torn
    assert not scan.finished and scan.truncated


# --- raw formats -----------------------------------------------------------------------------------------


def test_candump_reads_back_frame_for_frame(recording, frames, tmp_path, capsys):
    out = tmp_path / "s.log"
    rc, stdout, err = _export(capsys, recording, "--format", "candump", "-o", out)
    assert rc == 0, err
    assert f"{len(frames)} frames" in stdout
    got = list(can.LogReader(out))
    assert_same_frames(got, frames)
    # the recording's channel ("in-process") is no interface name: can0
    assert {m.channel for m in got} == {"can0"}
    assert not list(tmp_path.glob(".*.part"))


def test_candump_through_log2asc(recording, frames, tmp_path, capsys):
    if shutil.which("log2asc") is None:
        if os.environ.get("CI"):
            pytest.fail("log2asc (Debian can-utils) is missing on CI")
        pytest.skip("log2asc not installed (Debian package can-utils)")
    out = tmp_path / "s.log"
    assert _export(capsys, recording, "--format", "candump", "-o", out)[0] == 0
    asc = tmp_path / "s.asc"
    subprocess.run(["log2asc", "-I", str(out), "-O", str(asc), "can0"], check=True, timeout=60)
    line = re.compile(r"^\s*(\d+\.\d{6})\s+1\s+([0-9A-F]+)(x?)\s+Rx\s+d\s+(\d+)((?:\s+[0-9A-F]{2})*)\s*$")
    rows = [m for m in map(line.match, asc.read_text().splitlines()) if m]
    assert len(rows) == len(frames)
    t0 = frames[0]["timestamp_ns"]
    for m, w in zip(rows, frames, strict=True):
        assert int(m.group(2), 16) == w["id"]
        assert bool(m.group(3)) == w["is_extended"]
        assert int(m.group(4)) == w["dlc"]
        assert bytes.fromhex(m.group(5)) == base64.b64decode(w["data"])
        # log2asc writes times relative to the first frame, in µs
        assert abs(float(m.group(1)) - (w["timestamp_ns"] - t0) / 1e9) <= 1e-6


def test_candump_keeps_an_interface_name_and_takes_channel(recording, tmp_path, capsys):
    out = tmp_path / "c.log"
    assert _export(capsys, recording, "--format", "candump", "-o", out, "--channel", "vcan1")[0] == 0
    assert {m.channel for m in can.LogReader(out)} == {"vcan1"}
    assert X.interface_name("vcan0") == "vcan0"
    assert X.interface_name("slcan12") == "slcan12"
    assert X.interface_name("in-process") == "can0"
    assert X.interface_name("") == "can0"
    assert X.interface_name("a very long name 0") == "can0"


def test_asc_reads_back_frame_for_frame(recording, frames, tmp_path, capsys):
    out = tmp_path / "s.asc"
    assert _export(capsys, recording, "--format", "asc", "-o", out)[0] == 0
    assert_same_frames(list(can.ASCReader(out)), frames, relative=True)
    # absolute times from the headers: the recording's time, not the export's
    assert_same_frames(list(can.ASCReader(out, relative_timestamp=False)), frames)


def test_blf_reads_back_frame_for_frame(recording, frames, tmp_path, capsys):
    out = tmp_path / "s.blf"
    assert _export(capsys, recording, "--format", "blf", "-o", out)[0] == 0
    assert_same_frames(list(can.BLFReader(out)), frames)


def test_topic_and_window_select_frames(recording, frames, tmp_path, capsys):
    codec = load_codec()
    steer = codec.specs["STEER_CMD"].frame_id
    out = tmp_path / "steer.log"
    assert _export(capsys, recording, "--format", "candump", "-o", out, "--topic", "/can/STEER_CMD")[0] == 0
    want = [f for f in frames if f["id"] == steer]
    assert_same_frames(list(can.LogReader(out)), want)
    # a window in seconds from the recording's first message
    t0 = next(iter(read(recording))).log_time_ns
    out = tmp_path / "win.log"
    assert _export(capsys, recording, "--format", "candump", "-o", out, "--start", "0.2", "--end", "0.5")[0] == 0
    want = [f for f in frames if 0.2e9 <= f["timestamp_ns"] - t0 <= 0.5e9]
    assert_same_frames(list(can.LogReader(out)), want)


# --- tables -----------------------------------------------------------------------------------------------


def _signal_columns() -> list[str]:
    specs = sorted((s for s in load_codec().specs.values() if s.protected), key=lambda s: s.frame_id)
    return [f"{s.name}.{sig.name}" for s in specs for sig in s.signals]


def _float(cell: str) -> float | None:
    return None if cell == "" else float(cell)


def test_csv_one_column_per_signal_one_row_per_cycle(recording, decoded, tmp_path, capsys):
    out = tmp_path / "s.csv"
    rc, _, err = _export(capsys, recording, "--format", "csv", "-o", out)
    assert rc == 0, err
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert header == ["time_s", *_signal_columns()]
    assert len(set(header)) == len(header)
    assert len(body) == CYCLES
    t0 = next(iter(read(recording))).log_time_ns
    col = {name: i for i, name in enumerate(header)}
    for message, docs in decoded.items():
        assert len(docs) == CYCLES
        for k, doc in enumerate(docs):
            for sig, value in doc.items():
                if sig in ("timestamp_ns", "e2e"):
                    continue
                assert _float(body[k][col[f"{message}.{sig}"]]) == value, (message, sig, k)
    # a row is the plant's frames of cycle k and the controller's answer to them: time of its first frame
    firsts = [min(docs[k]["timestamp_ns"] for docs in decoded.values()) for k in range(CYCLES)]
    times = [float(r[0]) for r in body]
    assert all(math.isclose(t, (f - t0) / 1e9, abs_tol=1e-12) for t, f in zip(times, firsts, strict=True))
    assert times == sorted(times)


def test_parquet_has_the_same_table(recording, tmp_path, capsys):
    pq = pytest.importorskip("pyarrow.parquet")
    out_csv, out_pq = tmp_path / "s.csv", tmp_path / "s.parquet"
    assert _export(capsys, recording, "--format", "csv", "-o", out_csv)[0] == 0
    assert _export(capsys, recording, "--format", "parquet", "-o", out_pq)[0] == 0
    table = pq.read_table(out_pq)
    assert table.column_names == ["time_s", *_signal_columns()]
    with open(out_csv, newline="") as fh:
        body = list(csv.reader(fh))[1:]
    assert table.num_rows == len(body) == CYCLES
    data = table.to_pydict()
    for j, name in enumerate(table.column_names):
        assert data[name] == [_float(r[j]) for r in body], name
    assert table.schema.field("VEH_MOTION_1.VehSpeed").metadata[b"unit"]


def test_table_topic_and_e2e_columns(recording, decoded, tmp_path, capsys):
    out = tmp_path / "s.csv"
    rc, _, err = _export(capsys, recording, "--format", "csv", "-o", out, "--topic", "STEER_CMD",
                         "--topic", "/can/PLANT_STATUS", "--e2e")
    assert rc == 0, err
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    specs = load_codec().specs
    want = ["time_s"]
    for name in ("STEER_CMD", "PLANT_STATUS"):
        want += [f"{name}.{s.name}" for s in specs[name].signals] + [f"{name}.e2e"]
    assert rows[0] == want
    assert len(rows) - 1 == CYCLES
    e2e = rows[0].index("STEER_CMD.e2e")
    assert [r[e2e] for r in rows[1:]] == [d["e2e"] for d in decoded["STEER_CMD"]]


# --- errors -----------------------------------------------------------------------------------------------


def test_not_mcap_and_missing_input(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a recording\n")
    rc, _, err = _export(capsys, junk, "--format", "candump")
    assert rc == 2 and "not an MCAP file" in err and "Traceback" not in err
    rc, _, err = _export(capsys, tmp_path / "absent.mcap", "--format", "csv")
    assert rc == 2 and "cannot open" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.mcap"]


def test_unwritable_output(recording, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out in (tmp_path / "missing" / "s.log", blocker / "s.log", tmp_path):
        rc, _, err = _export(capsys, recording, "--format", "candump", "-o", out)
        assert rc == 2 and "cannot write" in err and "Traceback" not in err, (out, err)
    rc, _, err = _export(capsys, recording, "--format", "csv", "-o", recording)
    assert rc == 2 and "recording itself" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_a_failure_midway_leaves_nothing(recording, tmp_path, capsys, monkeypatch):
    def full_disk(self, msg):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(can.CanutilsLogWriter, "on_message_received", full_disk)
    out = tmp_path / "s.log"
    rc, _, err = _export(capsys, recording, "--format", "candump", "-o", out)
    assert rc == 2 and "No space left on device" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_recording_without_raw_frames(tmp_path, capsys):
    from mcap.writer import Writer

    path = tmp_path / "telemetry-only.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/hil/plant/state", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=json.dumps({"a": 1}).encode())
        w.finish()
    for fmt, what in (("candump", "no /can/raw"), ("csv", "no decoded /can/<MESSAGE>")):
        rc, _, err = _export(capsys, path, "--format", fmt, "-o", tmp_path / f"o.{fmt}")
        assert rc == 2 and what in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["telemetry-only.mcap"]


def test_bad_arguments(recording, tmp_path, capsys):
    for argv, what in ((["--topic", "/hil/plant/state"], "hil mcap cat"), (["--topic", "NOPE"], "NOPE"),
                       (["--start", "2", "--end", "1"], "--end"), (["--channel", "a b"], "--channel")):
        rc, _, err = _export(capsys, recording, "--format", "csv", "-o", tmp_path / "o.csv", *argv)
        assert rc == 2 and what in err and "Traceback" not in err, (argv, err)
    assert list(tmp_path.iterdir()) == []


def _rechunked(src: Path, dst: Path, chunk_size: int = 16 * 1024) -> Path:
    """``src`` rewritten with small chunks (a live recorder flushes about every 0.5 s; the simulated one never)."""
    from mcap.writer import CompressionType, Writer

    from hil.recording.reader import ReadResult

    res = ReadResult()
    msgs = list(read(src, result=res))
    with open(dst, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start()
        for att in res.attachments:
            w.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in res.schemas.items()}
        channels = {c.topic: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id])
                    for c in res.channels.values()}
        for m in msgs:
            w.add_message(channels[m.topic], log_time=m.log_time_ns, publish_time=m.publish_time_ns, data=m.data)
        w.finish()
    return dst


def test_killed_recording_exports_what_is_there(recording, frames, tmp_path, capsys):
    whole = _rechunked(recording, tmp_path / "small-chunks.mcap")
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    want = [m.json() for m in read(cut, topics=[F.RAW_TOPIC])]
    assert 0 < len(want) < len(frames)
    out = tmp_path / "k.log"
    rc, _, err = _export(capsys, cut, "--format", "candump", "-o", out)
    assert rc == 0 and "not finished" in err, err
    assert_same_frames(list(can.LogReader(out)), want)
    # torn inside its first chunk: nothing complete, and the message says why
    cut.write_bytes(recording.read_bytes()[: recording.stat().st_size // 2])
    rc, _, err = _export(capsys, cut, "--format", "csv", "-o", tmp_path / "k.csv")
    assert rc == 2 and "not finished" in err and "Traceback" not in err
    assert not (tmp_path / "k.csv").exists()


def test_cli_subprocess_default_output(recording, tmp_path):
    src = tmp_path / "rec.mcap"
    shutil.copy(recording, src)
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "export", str(src), "--format", "blf"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "rec.blf").is_file()
    assert "Traceback" not in proc.stderr
