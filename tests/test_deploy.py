"""deploy/: Zenoh configs stay on loopback without multicast; systemd units start real commands."""

import configparser
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from hil_cli.main import build_parser
from tests.conftest import ROOT, free_port

DEPLOY = Path(ROOT) / "deploy"

ZENOH_PROBE = r"""
import json, sys, time, threading
import psutil, zenoh
listen_cfg, connect_cfg, port = sys.argv[1], sys.argv[2], sys.argv[3]
def load(path):
    cfg = zenoh.Config.from_file(path)
    # Same file, a free port, so the test never collides with a running stack.
    for key in ("listen/endpoints", "connect/endpoints"):
        eps = json.loads(cfg.get_json(key))
        cfg.insert_json5(key, json.dumps([e.replace(":7447", ":" + port) for e in eps]))
    return cfg
a = zenoh.open(load(listen_cfg))
b = zenoh.open(load(connect_cfg))
got = threading.Event()
sub = a.declare_subscriber("hil/test/probe", lambda s: got.set())
time.sleep(0.5)
for _ in range(50):
    b.put("hil/test/probe", b"x")
    if got.wait(0.1):
        break
conns = psutil.Process().net_connections(kind="inet")
print(json.dumps({
    "received": got.is_set(),
    "listen": [c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN],
    "udp": [[c.laddr.ip, c.laddr.port] for c in conns if c.type == 2],
    "remote": [c.raddr.ip for c in conns if c.raddr],
}))
sub.undeclare(); b.close(); a.close()
"""


def test_zenoh_configs_are_loopback_only_without_multicast():
    from tests.netcheck import igmp_groups

    before = igmp_groups()
    proc = subprocess.run([sys.executable, "-c", ZENOH_PROBE, str(DEPLOY / "zenoh/peer-listen.json5"),
                           str(DEPLOY / "zenoh/peer-connect.json5"), str(free_port())],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["received"], "a put did not arrive between the two configured sessions"
    assert result["listen"] and all(ip in ("127.0.0.1", "::1") for ip in result["listen"])
    assert result["udp"] == [], "no UDP socket: no multicast scouting"
    assert all(ip in ("127.0.0.1", "::1") for ip in result["remote"])
    assert igmp_groups() <= before, "no multicast group joined"


@pytest.mark.parametrize("unit", sorted(p.name for p in (DEPLOY / "systemd").glob("*.service")))
def test_systemd_units_run_existing_commands(unit):
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    parser.read(DEPLOY / "systemd" / unit)
    assert parser["Unit"]["Description"]
    assert parser["Install"]["WantedBy"] == "multi-user.target"
    argv = shlex.split(parser["Service"]["ExecStart"])
    if argv[0].endswith("/.venv/bin/hil"):
        args = build_parser().parse_args(argv[1:])  # raises SystemExit for an unknown command or option
        assert callable(args.func)
        if "--host" in argv:
            assert argv[argv.index("--host") + 1] == "127.0.0.1"
    else:
        assert argv[0].startswith("/opt/hil4ws/deploy/")
        assert (DEPLOY / argv[0].removeprefix("/opt/hil4ws/deploy/")).exists()
