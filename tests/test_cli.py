import re
import subprocess
import sys
import threading
import time

import can

from hil.bus import BusConfig, open_bus
from hil.contract import load_codec
from hil_cli.main import build_parser
from tests.conftest import ROOT, free_port


def subcommand_paths(parser, prefix=()):
    for action in parser._actions:
        if hasattr(action, "choices") and isinstance(action.choices, dict):
            for name, sub in action.choices.items():
                yield (*prefix, name)
                yield from subcommand_paths(sub, (*prefix, name))


def test_every_command_has_help():
    paths = list(subcommand_paths(build_parser()))
    assert {("up",), ("bus",), ("bus", "up"), ("bus", "monitor"), ("bus", "load"), ("bus", "dump"),
            ("exchange",)} <= set(paths)
    for path in [(), *paths]:
        proc = subprocess.run([sys.executable, "-m", "hil_cli", *path, "--help"], capture_output=True, text=True,
                              timeout=60, cwd=ROOT)
        assert proc.returncode == 0, (path, proc.stderr)
        assert proc.stdout.startswith("usage: hil"), path


def test_bad_input_is_a_clear_error_not_a_traceback():
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "bus", "monitor", "--bus", "hub", "--hub-port",
                           str(free_port()), "--no-autostart-hub", "--once"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert "hil bus up" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "bus", "load", "--bus", "nope"], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr


def _send_frames(port, n, stop):
    codec = load_codec()
    with open_bus(BusConfig(backend="hub", hub_port=port, autostart_hub=False)) as h:
        for i in range(n):
            if stop.is_set():
                return
            fid, data = codec.encode("VEH_MOTION_1", {"VehSpeed": 25.0, "LongAccel": 0.0, "LatAccel": 0.01 * i})
            h.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            time.sleep(0.01)


def test_dump_prints_candump_log_format(hub_port):
    port, _ = hub_port
    proc = subprocess.Popen([sys.executable, "-m", "hil_cli", "bus", "dump", "--bus", "hub", "--hub-port", str(port),
                             "--count", "5", "--duration", "20"], stdout=subprocess.PIPE, text=True)
    stop = threading.Event()
    try:
        time.sleep(1.0)
        sender = threading.Thread(target=_send_frames, args=(port, 50, stop))
        sender.start()
        out, _ = proc.communicate(timeout=30)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    sender.join()
    lines = out.strip().splitlines()
    assert len(lines) == 5
    for line in lines:
        assert re.fullmatch(r"\(\d+\.\d{6}\) hub0 120#[0-9A-F]{16}", line), line


def test_monitor_shows_decoded_signals_rates_and_validity(hub_port):
    port, _ = hub_port
    stop = threading.Event()
    sender = threading.Thread(target=_send_frames, args=(port, 300, stop))
    proc = subprocess.Popen([sys.executable, "-m", "hil_cli", "bus", "monitor", "--bus", "hub", "--hub-port",
                             str(port), "--once", "--duration", "2.5"], stdout=subprocess.PIPE, text=True,
                            env={"COLUMNS": "200", "PATH": ""})
    try:
        time.sleep(0.8)
        sender.start()
        out, _ = proc.communicate(timeout=30)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    sender.join()
    assert proc.returncode == 0
    row = next(line for line in out.splitlines() if "VEH_MOTION_1" in line)
    assert "0x120" in row and "valid" in row and "VehSpeed=25" in row
    hz = int(re.search(r"│\s+(\d+)\s+│\s+valid", row).group(1))
    assert 30 <= hz <= 110  # sent at about 100 Hz minus sleep overshoot
    assert "E2E totals" in out
