"""Acceptance (b): the plant and controller processes exchange the full message set over a real vcan0.

The kernel here has no CAN, so the exchange runs inside a QEMU guest booted on Debian's kernel with this
machine's root shared read-only: a job in the test run's guest (``vcan_guest``, tests/qemu_guest.py), on the
job's own vcan interface ``$HIL_VCAN``. Under TCG the guest is about ten times slower, so the
10 ms pace is not held there, and a paced plant overruns the controller's socket buffer whenever the host
stalls the guest (CI saw 28 of 1000 cycles dropped that way). What this checks is function, so the plant runs
in lockstep: every frame arrives, decodes, passes E2E, in order, over the kernel's own CAN stack. Skipped
without QEMU unless HIL_REQUIRE_QEMU=1 (CI).
"""

import json
import shlex
import sys

import pytest

from tests.conftest import ROOT, scaled

CYCLES = 1000


@pytest.mark.qemu
@pytest.mark.slow
def test_two_processes_exchange_1000_cycles_over_real_vcan0(vcan_guest):
    py = shlex.quote(sys.executable)
    script = f"""
set -e
cd {shlex.quote(ROOT)}
out=$(mktemp -d)
{py} -m hil.exchange --role controller --bus socketcan --channel "$HIL_VCAN" --cycles {CYCLES} \
    --idle-timeout 60 > $out/ctrl.out &
cpid=$!
i=0
until grep -q READY $out/ctrl.out 2>/dev/null; do
  i=$((i+1)); [ $i -lt 1200 ] || {{ echo "controller never ready"; exit 9; }}; sleep 0.1
done
{py} -m hil.exchange --role plant --bus socketcan --channel "$HIL_VCAN" --cycles {CYCLES} --lockstep \
    --reply-timeout {scaled(30):g} \
    > $out/plant.out || true
wait $cpid || true
echo "PLANT_REPORT $(tail -n 1 $out/plant.out)"
echo "CTRL_REPORT $(tail -n 1 $out/ctrl.out)"
"""
    result = vcan_guest.run(script, timeout_s=scaled(900))
    assert result.returncode == 0, result.output[-3000:]
    reports = {}
    for line in result.output.splitlines():
        for tag in ("PLANT_REPORT ", "CTRL_REPORT "):
            if line.startswith(tag):
                reports[tag.strip()] = json.loads(line[len(tag):])
    assert set(reports) == {"PLANT_REPORT", "CTRL_REPORT"}, result.output[-3000:]
    plant, ctrl = reports["PLANT_REPORT"], reports["CTRL_REPORT"]
    for r in (plant, ctrl):
        assert r["backend"] == "socketcan"
        assert r["errors"] == [] and r["clean"], json.dumps(r, sort_keys=True)
        assert r["cycles_checked"] == CYCLES and r["cycles_sent"] == CYCLES
        assert r["incomplete_cycles"] == 0 and r["misordered"] == 0 and r["value_mismatches"] == 0
        assert not any(r["e2e_errors"].values())
    assert ctrl["frames_received"] == 7 * CYCLES
    assert plant["frames_received"] == 4 * CYCLES
    print(f"guest job {result.total_s:.1f} s, "
          f"round trip p50 {plant['rtt_p50_ms']} ms (TCG)")
