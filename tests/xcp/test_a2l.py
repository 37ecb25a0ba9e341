"""`hil a2l`: the A2L passes a2ltool's strict check (its IF_DATA parses against its A2ML), describes every
parameter and signal, and every CHARACTERISTIC uploads, at the A2L's own address, the controller's value."""

import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from controller_svc.params.store import ParameterStore
from controller_svc.xcp.core.signals import SIGNALS
from tests.conftest import ROOT
from tests.xcp.xcplib import ControllerProcess, pyxcp_master, write_pyxcp_config

A2LTOOL = shutil.which("a2ltool", path=str(Path(sys.executable).parent)) or shutil.which("a2ltool")
pytestmark = pytest.mark.skipif(A2LTOOL is None, reason="a2ltool (pip install a2ltool) is not installed")


def write_a2l(path: Path, *extra: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "a2l", "--out", str(path), *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return path.read_text()


def a2ltool(*args) -> subprocess.CompletedProcess:
    return subprocess.run([A2LTOOL, *map(str, args)], capture_output=True, text=True, timeout=60)


def characteristics(text: str) -> dict[str, tuple[int, str, float, float, str]]:
    """name -> (address, record layout, lower, upper, compu method), read from the A2L text itself."""
    out = {}
    for m in re.finditer(r"/begin CHARACTERISTIC (\S+) .*\n\s+VALUE 0x([0-9A-F]+) (\S+) \S+ (\S+) (\S+) (\S+)", text):
        out[m.group(1)] = (int(m.group(2), 16), m.group(3), float(m.group(5)), float(m.group(6)), m.group(4))
    return out


@pytest.fixture(scope="module", params=["default", "1.71"])
def a2l_file(request, tmp_path_factory):
    """The A2L as `hil a2l` writes it: the default (ASAP2 1.70) and with --asap2-version 1.71."""
    path = tmp_path_factory.mktemp("a2l") / f"hil4ws_controller-{request.param}.a2l"
    write_a2l(path, *([] if request.param == "default" else ["--asap2-version", request.param]))
    return path


def test_the_asap2_version_is_1_70_unless_asked_and_the_file_has_no_pageless_data_segment(a2l_file):
    text = a2l_file.read_text()
    asked = a2l_file.stem.rsplit("-", 1)[1]
    assert text.splitlines()[0] == ("ASAP2_VERSION 1 71" if asked == "1.71" else "ASAP2_VERSION 1 70")
    # Every DATA segment is a calibration segment with its XCP pages (a ROM segment without pages beside a
    # two-page one is the layout CANape is known to trip on); the EPK is still at ADDR_EPK.
    segments = re.findall(r"/begin MEMORY_SEGMENT (\S+) .*?\n\s+(\S+) (\S+).*?/end MEMORY_SEGMENT", text, re.S)
    assert [(name, kind) for name, kind, _ in segments] == [("CAL_PARAMS", "DATA"), ("MEAS_SIGNALS", "VARIABLES")]
    cal = text[text.index("/begin MEMORY_SEGMENT CAL_PARAMS"):text.index("/begin MEMORY_SEGMENT MEAS_SIGNALS")]
    assert "/begin PAGE 0" in cal and "/begin PAGE 1" in cal
    assert re.search(r"ADDR_EPK 0x[0-9A-F]+", text)


def test_asap2_versions_by_option_and_a_bad_one_refused(tmp_path):
    assert write_a2l(tmp_path / "a.a2l").startswith("ASAP2_VERSION 1 70\n")
    assert write_a2l(tmp_path / "b.a2l", "--asap2-version", "1.71").startswith("ASAP2_VERSION 1 71\n")
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "a2l", "--asap2-version", "1.6", "--out",
                           str(tmp_path / "c.a2l")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "invalid choice: '1.6'" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "c.a2l").exists()
    # The parser names the versions itself (it must not import the generator): the two lists are one.
    from controller_svc.xcp.core.a2l import ASAP2_VERSIONS, DEFAULT_ASAP2_VERSION
    from hil_cli.main import build_parser
    from tests.test_cli import _parser_at

    option = next(a for a in _parser_at(build_parser(), ["a2l"])._actions if a.dest == "asap2_version")
    assert tuple(option.choices) == tuple(ASAP2_VERSIONS) and option.default == DEFAULT_ASAP2_VERSION


def test_the_a2l_passes_a2ltool_strict_and_every_if_data_parses_against_its_a2ml(a2l_file, tmp_path):
    check = a2ltool("--check", "--strict", a2l_file)
    assert check.returncode == 0 and "No problems found" in check.stdout + check.stderr, check.stdout + check.stderr
    clean = tmp_path / "clean.a2l"
    assert a2ltool("--ifdata-cleanup", "-o", clean, a2l_file).returncode == 0
    n = a2l_file.read_text().count("/begin IF_DATA")
    assert n == clean.read_text().count("/begin IF_DATA") == 1 + 1 + len(SIGNALS), "no IF_DATA was dropped"
    xcp = a2ltool("--show-xcp", a2l_file).stdout
    assert "0x7E0" in xcp and "0x7E1" in xcp and "500 kbps" in xcp


def test_the_checks_can_fail(a2l_file, tmp_path):
    """The same checks reject a broken copy: they are not vacuous."""
    text = a2l_file.read_text()
    bad_ref = tmp_path / "bad_ref.a2l"
    bad_ref.write_text(text.replace("RL_FLOAT32 0 CM_kg", "RL_FLOAT32 0 CM_nonexistent", 1))
    assert a2ltool("--check", "--strict", bad_ref).returncode != 0
    bad_ifdata = tmp_path / "bad_ifdata.a2l"
    bad_ifdata.write_text(text.replace("BAUDRATE 500000", "BAUDRATE fast"))
    clean = tmp_path / "clean.a2l"
    a2ltool("--ifdata-cleanup", "-o", clean, bad_ifdata)
    assert clean.read_text().count("/begin IF_DATA") == text.count("/begin IF_DATA") - 1


def test_the_a2l_describes_every_parameter_with_the_stores_limits_and_every_signal(a2l_file):
    text = a2l_file.read_text()
    chars = characteristics(text)
    specs = ParameterStore.specs()
    assert list(chars) == [s.name for s in specs]
    for s in specs:
        _address, layout, lower, upper, cm = chars[s.name]
        assert layout == ("RL_FLOAT32" if s.type == "float" else "RL_SLONG")
        assert (lower, upper) == (pytest.approx(s.min, rel=1e-15), pytest.approx(s.max, rel=1e-15)), s.name
        assert re.search(rf"/begin COMPU_METHOD {cm} .* IDENTICAL \S+ \"{re.escape(s.unit)}\"", text), s.name
    meas = re.findall(r"/begin MEASUREMENT (\S+) ", text)
    assert meas == [g.name for g in SIGNALS]
    for block in {s.block for s in specs} | {g.group for g in SIGNALS}:
        assert f"/begin GROUP {block} " in text
    for needle in ("/begin MOD_PAR", "ADDR_EPK 0x", "/begin MEMORY_SEGMENT CAL_PARAMS", "/begin PAGE 0",
                   "/begin PAGE 1", "/begin MOD_COMMON", "BYTE_ORDER MSB_LAST", "/begin RECORD_LAYOUT RL_FLOAT32",
                   "/begin DAQ DYNAMIC", "/begin EVENT \"cycle_10ms\"", "/begin XCP_ON_CAN", "/begin A2ML"):
        assert needle in text, needle


def test_a_second_parser_reads_every_characteristic_at_the_address_the_slave_serves(a2l_file, tmp_path):
    """pyA2L (pya2ldb, its own ANTLR grammar) reads the file; each CHARACTERISTIC's address, uploaded from the
    slave, gives the store's value, and its limits are the store's."""
    import pya2l  # why: a test-only parser, ~1 s to import
    from pya2l import model

    from controller_svc.xcp.core.memory import MemoryMap
    from controller_svc.xcp.core.slave import XcpSlave

    store = ParameterStore()
    slave = XcpSlave(MemoryMap(store.specs()), store)
    slave.command(bytes((0xFF, 0)), 0)
    session = pya2l.import_a2l(str(a2l_file), in_memory=True, progress_bar=False, loglevel="WARN",
                               output_dir=tmp_path)
    try:   # closed here: left to the garbage collector, its SQLite connection is closed from another thread
        chars = {c.name: (c.address, c.deposit, c.lowerLimit, c.upperLimit)
                 for c in session.query(model.Characteristic).all()}
    finally:
        session.close()
    assert list(chars) == [s.name for s in store.specs()]
    values = store.values()
    for s in store.specs():
        address, deposit, lower, upper = chars[s.name]
        assert (lower, upper) == (pytest.approx(s.min, rel=1e-15), pytest.approx(s.max, rel=1e-15))
        raw = slave.read(address, 4)
        got = struct.unpack("<f" if str(deposit) == "RL_FLOAT32" else "<i", raw)[0]
        assert got == pytest.approx(values[s.name], rel=1e-6), s.name


@pytest.mark.slow
def test_every_characteristic_uploads_the_controllers_value_at_its_a2l_address(a2l_file, broker, tmp_path):
    text = a2l_file.read_text()
    chars = characteristics(text)
    overrides = {"smc.reaching_gain_lambda_1ps": 12.5, "allocation.osqp_max_iter": 350, "vehicle.mass_kg": 1901.5}
    args = [a for n, v in overrides.items() for a in ("--param", f"{n}={v}")]
    ctrl = ControllerProcess(broker.channel, tmp_path / "ctrl", *args)
    try:
        expected = ParameterStore().values() | overrides
        with pyxcp_master(write_pyxcp_config(tmp_path / "pyxcp_conf.py", broker.channel)) as x:
            x.connect()
            x.getCommModeInfo()
            assert x.identifier(5) == re.search(r'EPK "([^"]+)"', text).group(1)
            for name, (address, layout, *_rest) in chars.items():
                raw = x.shortUpload(4, address)
                got = struct.unpack("<f" if layout == "RL_FLOAT32" else "<i", raw)[0]
                want = struct.unpack("<f", struct.pack("<f", expected[name]))[0] if layout == "RL_FLOAT32" \
                    else expected[name]
                assert got == want, name
            x.disconnect()
    finally:
        ctrl.kill()
