"""`hil export --format mf4`, checked with readers that are not ours: asammdf reads the decoded groups (units,
value descriptions, one sample per recorded message, the recorded values), python-can's MF4Reader the bus log
frame for frame, and the reference values come from the recording through the `mcap` package's own reader and the
DBC through cantools. And: `import can` stays free of asammdf, the error without it is one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import can
import can.io.mf4
import cantools
import pytest
from mcap.reader import make_reader

from evaluation.runner import RunConfig
from evaluation.session_sim import CalibrationStep, record_in_process
from hil.recording import export as X
from hil.recording import format as F
from hil.recording import mf4
from hil_cli.main import main
from tests.recording.reclib import assert_same_frames

ROOT = Path(__file__).resolve().parents[2]
CYCLES = 120
CHANGES = (CalibrationStep(cycle=30, name="smc.reaching_gain_lambda_1ps", value=14.0, source="dashboard"),
           CalibrationStep(cycle=80, name="smc.switching_gain_epsilon_1ps", value=0.9, source="cli"))


@pytest.fixture(scope="module")
def asammdf():
    if why := mf4.load_asammdf():
        if os.environ.get("CI"):
            pytest.fail(f"asammdf is missing on CI (./dev test installs it): {why}")
        pytest.skip(why)
    import asammdf

    return asammdf


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=80), tmp_path_factory.mktemp("rec"),
                                changes=CHANGES, max_cycles=CYCLES)
    return path


@pytest.fixture(scope="module")
def recorded(recording) -> tuple[dict[str, list], bytes]:
    """Every message by topic as (log time ns, JSON), and the DBC attachment: the `mcap` package's reader."""
    by_topic: dict[str, list] = {}
    with open(recording, "rb") as fh:
        reader = make_reader(fh)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        fh.seek(0)
        (dbc,) = [a.data for a in make_reader(fh).iter_attachments() if a.name == F.DBC_ATTACHMENT]
    return by_topic, dbc


@pytest.fixture(scope="module")
def exported(asammdf, recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("mf4") / "s.mf4"
    path, counts = X.export(recording, "mf4", out, e2e=True)
    mdf = asammdf.MDF(path)
    yield path, counts, mdf
    mdf.close()


def _groups(mdf) -> list[str]:
    return [g.channel_group.acq_name for g in mdf.groups]


def test_one_group_per_message_with_the_dbcs_units_counts_and_values(exported, recorded):
    _, counts, mdf = exported
    by_topic, dbc_text = recorded
    db = cantools.database.load_string(dbc_text.decode(), database_format="dbc")
    decoded = [m for m in sorted(db.messages, key=lambda m: m.frame_id) if F.frame_topic(m.name) in by_topic]
    assert len(decoded) == counts["messages"] == 11
    groups = _groups(mdf)
    assert groups[3:] == [m.name for m in decoded] + [mf4.CALIBRATION_GROUP]  # after the bus log's three
    start_s = mdf.header.start_time.timestamp()
    with_text = 0
    for message in decoded:
        want = by_topic[F.frame_topic(message.name)]
        assert len(want) == CYCLES
        group = groups.index(message.name)
        names = [c.name for c in mdf.groups[group].channels]
        assert mdf.groups[group].channel_group.cycles_nr == len(want)
        for sig in message.signals:
            if sig.name.endswith(("_CRC", "_COUNTER")):
                assert f"{message.name}.{sig.name}" not in names
                continue
            got = mdf.get(f"{message.name}.{sig.name}", group=group, raw=True)
            assert got.unit == (sig.unit or ""), sig.name
            assert list(got.samples) == [doc[sig.name] for _, doc in want], sig.name
            assert all(abs(start_s + t - doc["timestamp_ns"] / 1e9) <= 1e-6
                       for t, (_, doc) in zip(got.timestamps, want, strict=True))
            if sig.choices:
                with_text += 1
                text = mdf.get(f"{message.name}.{sig.name}", group=group).samples
                assert [t.decode() for t in text] == [str(sig.choices[doc[sig.name]]) for _, doc in want]
            else:
                assert got.conversion is None
        verdicts = mdf.get(f"{message.name}.e2e", group=group).samples
        assert [v.decode() for v in verdicts] == [doc["e2e"] for _, doc in want]
    assert with_text == 5  # Strategy, CtrlMode, SteerModeReq, PlantMode, Manoeuvre
    assert counts["samples"] == CYCLES * len(decoded)


def test_the_decoded_channels_equal_hil_mcap_cat_of_the_same_signals(exported, recording, capsys):
    _, _, mdf = exported
    groups = _groups(mdf)
    for name in ("VEH_MOTION_1", "STEER_CMD", "CTRL_STATUS"):
        capsys.readouterr()
        assert main(["mcap", "cat", "--topic", F.frame_topic(name), str(recording)]) == 0
        docs = [json.loads(line)["message"] for line in capsys.readouterr().out.splitlines()]
        group = groups.index(name)
        channels = [c.name for c in mdf.groups[group].channels if c.name.startswith(f"{name}.")
                    and not c.name.endswith(".e2e")]
        assert channels and len(docs) == CYCLES
        for channel in channels:
            got = mdf.get(channel, group=group, raw=True).samples
            assert list(got) == [doc[channel.split(".", 1)[1]] for doc in docs], channel


def test_the_bus_log_reads_back_frame_for_frame(exported, recorded):
    path = exported[0]
    want = [doc for _, doc in recorded[0][F.RAW_TOPIC]]
    with can.MF4Reader(path) as reader:
        got = sorted(reader, key=lambda m: m.timestamp)
    assert_same_frames(got, want)


def test_the_calibration_log_is_a_group_with_the_recorded_changes(exported, recorded):
    _, counts, mdf = exported
    want = recorded[0][F.CALIBRATION_TOPIC]
    assert counts["calibration"] == len(want) == len(CHANGES)
    group = _groups(mdf).index(mf4.CALIBRATION_GROUP)
    start_s = mdf.header.start_time.timestamp()
    for key in ("parameter", "page", "source", "op", "old", "new", "version", "cycle"):
        got = mdf.get(f"calibration.{key}", group=group)
        values = [v.decode() if isinstance(v, bytes) else v for v in got.samples.tolist()]
        assert values == [doc[key] for _, doc in want], key
        assert all(abs(start_s + t - log_ns / 1e9) <= 1e-6 for t, (log_ns, _) in zip(got.timestamps, want,
                                                                                        strict=True))
    assert [(c.name, c.value, c.source) for c in CHANGES] == [(d["parameter"], d["new"], d["source"])
                                                            for _, d in want]


def test_topic_selects_frames_and_groups_and_the_summary_line(asammdf, recording, recorded, tmp_path, capsys):
    by_topic = recorded[0]
    out = tmp_path / "steer.mf4"
    assert main(["export", str(recording), "--format", "mf4", "-o", str(out), "--topic", "STEER_CMD"]) == 0
    stdout = capsys.readouterr().out
    assert f"{CYCLES} frames, 1 message group ({CYCLES} samples), {len(CHANGES)} calibration changes" in stdout
    with asammdf.MDF(out) as mdf:
        assert _groups(mdf)[3:] == ["STEER_CMD", mf4.CALIBRATION_GROUP]
        assert "STEER_CMD.e2e" not in [c.name for c in mdf.groups[3].channels]  # only with --e2e
    steer = cantools.database.load_string(recorded[1].decode()).get_message_by_name("STEER_CMD").frame_id
    with can.MF4Reader(out) as reader:
        assert_same_frames(list(reader), [d for _, d in by_topic[F.RAW_TOPIC] if d["id"] == steer])
    # the bus log alone
    out = tmp_path / "raw.mf4"
    assert main(["export", str(recording), "--format", "mf4", "-o", str(out), "--topic", F.RAW_TOPIC]) == 0
    assert "0 message groups" in capsys.readouterr().out
    with asammdf.MDF(out) as mdf:
        assert _groups(mdf)[3:] == [mf4.CALIBRATION_GROUP]
    # the calibration log is always in: asking for it is refused with why, in one line, and nothing is written
    out = tmp_path / "cal.mf4"
    assert main(["export", str(recording), "--format", "mf4", "-o", str(out), "--topic", F.CALIBRATION_TOPIC]) == 2
    err = capsys.readouterr().err
    assert "always holds the calibration log" in err and len(err.strip().splitlines()) == 1 and not out.exists()


def _with_nulls(src: Path, dst: Path, topic: str, k: int, names: tuple[str, ...]) -> Path:
    """``src`` with the ``k``-th message of ``topic`` holding null for ``names`` (what the recorder writes for a
    frame it cannot decode), through the `mcap` package's reader and writer."""
    from mcap.writer import Writer

    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader, w = make_reader(fh), Writer(out)
        w.start()
        for a in reader.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        fh.seek(0)
        schemas, channels, seen = {}, {}, 0
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.id not in channels:
                if schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            data = message.data
            if channel.topic == topic:
                if seen == k:
                    data = json.dumps({**json.loads(data), **dict.fromkeys(names)}).encode()
                seen += 1
            w.add_message(channels[channel.id], log_time=message.log_time, publish_time=message.publish_time,
                          data=data)
        w.finish()
    return dst


def test_a_null_is_an_invalid_sample(asammdf, recording, recorded, tmp_path):
    # integers with and without value descriptions, a float
    nulls = {"CTRL_STATUS": ("Strategy", "FaultFlags"), "VEH_MOTION_1": ("VehSpeed",)}
    src = recording
    for message, names in nulls.items():
        src = _with_nulls(src, tmp_path / f"{message}.mcap", F.frame_topic(message), 7, names)
    out, _ = X.export(src, "mf4", tmp_path / "nulls.mf4")
    with asammdf.MDF(out) as mdf:
        for message, names in nulls.items():
            want = [doc for _, doc in recorded[0][F.frame_topic(message)]]
            group = _groups(mdf).index(message)
            for name in {*names, "ParamVersion" if message == "CTRL_STATUS" else "LatAccel"}:
                whole = mdf.get(f"{message}.{name}", group=group, raw=True, ignore_invalidation_bits=True)
                assert len(whole) == len(want)
                invalid = [] if whole.invalidation_bits is None else list(whole.invalidation_bits.nonzero()[0])
                assert invalid == ([7] if name in names else []), name
                valid = mdf.get(f"{message}.{name}", group=group, raw=True)  # without the invalid samples
                assert list(valid.samples) == [d[name] for i, d in enumerate(want) if name not in names or i != 7]


def test_a_failure_midway_leaves_nothing(asammdf, recording, tmp_path, capsys, monkeypatch):
    def full_disk(self, log):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(mf4._CalibrationLog, "write", full_disk)
    rc = main(["export", str(recording), "--format", "mf4", "-o", str(tmp_path / "s.mf4")])
    err = capsys.readouterr().err
    assert rc == 2 and "No space left on device" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_without_asammdf_one_line_and_exit_2(recording, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "asammdf", None)  # import asammdf raises ImportError
    monkeypatch.setattr(can.io.mf4, "asammdf", None)
    rc = main(["export", str(recording), "--format", "mf4", "-o", str(tmp_path / "s.mf4")])
    err = capsys.readouterr().err
    assert rc == 2 and "needs asammdf" in err and str(mf4.PREFIX) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_import_can_leaves_asammdf_alone():
    """The services' `import can` finds no asammdf: it lives beside the venv, on sys.path only for the export."""
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["mf4"]
    assert extra == [mf4.ASAMMDF]
    probe = "import can, sys; print(sorted({m.split('.')[0] for m in sys.modules} & {'asammdf', 'pandas'}))"
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]", ("asammdf is importable without the export's prefix: every `import can` "
                                         f"loads it ({proc.stdout.strip()}); ./dev installs it in {mf4.PREFIX}")
