"""An independent reference for the timed bus's measured load: can-utils' `canbusload -e` (exact stuffing) on a
real vcan in the test run's QEMU guest (tests/qemu_guest.py), fed the same frames.

The frames: five seconds of the contract, generated from the DBC (hil.exchange's deterministic signal patterns,
the codec's counters and CRCs): every 10 ms the plant's seven frames, and 2 ms later the controller's four. In the
guest `canplayer` replays them onto the job's vcan with their timing while `canbusload -e IFACE@500000` counts
each second's frames and bits (canframelen.c's CFL_EXACT, 3-bit intermission included). Here the same frames go
into hil.core.canbus's TimedBus at 500 kbit/s in simulated time, and its stats give the load over whole seconds.
Checked: every frame and every bit canbusload counted over the replay is what our bus sent, and the load of each
full second canbusload printed is our bus's load within 0.5 percentage points. canbusload and canplayer come from
Debian's can-utils on this machine (the guest runs on its root); skipped without QEMU or can-utils unless
HIL_REQUIRE_QEMU=1 (CI).
"""

from __future__ import annotations

import os
import re
import shlex
import shutil

import pytest

from hil.contract import load_codec
from hil.core.canbus import TimedBus
from hil.core.canframe import Frame
from hil.exchange import cycle_values
from tests.conftest import scaled

BPS = 500_000
CYCLES = 500
CYCLE_NS = 10_000_000
ANSWER_NS = 2_000_000
S = 1_000_000_000
LINE = re.compile(r"^\s*(\S+)@(\d+)\s+(\d+)\s+(\d+)\s+(\d+)\s+(\d+)%")


def contract_traffic() -> list[tuple[int, str, int, bytes]]:
    """(t_ns, sender, ID, data) of CYCLES cycles of the plant's and the controller's frames, in time order."""
    codec = load_codec()
    plant, ctrl = codec.sent_by("PLANT"), codec.sent_by("CONTROLLER")
    out = []
    for k in range(CYCLES):
        for sender, specs, t in (("plant", plant, k * CYCLE_NS), ("controller", ctrl, k * CYCLE_NS + ANSWER_NS)):
            for spec in specs:
                frame_id, data = codec.encode(spec.name, cycle_values(spec, k))
                out.append((t, sender, frame_id, data))
    return out


def our_bus(traffic) -> tuple[TimedBus, dict[int, object]]:
    """The frames through our timed bus in simulated time; its stats at every whole second."""
    bus = TimedBus(BPS)
    nodes = {name: bus.add_node(name) for name in ("plant", "controller")}
    snapshots = {}
    for t, sender, frame_id, data in traffic:
        for s in range(len(snapshots), t // S + 1):   # a snapshot at each whole second before this frame
            bus.advance(s * S)
            snapshots[s] = bus.stats()
        bus.advance(t)
        assert bus.submit(nodes[sender], Frame(frame_id, dlc=len(data), data=data), t)
    end = (traffic[-1][0] // S + 2) * S
    for s in range(len(snapshots), end // S + 1):
        bus.advance(s * S)
        snapshots[s] = bus.stats()
    return bus, snapshots


def candump_log(traffic, iface: str = "can0") -> str:
    """The frames as a `candump -L` log (what canplayer replays), starting at an arbitrary epoch."""
    base = 1_700_000_000 * S
    return "".join(f"({(base + t) // S}.{(base + t) % S // 1000:06d}) {iface} {frame_id:03X}#{data.hex().upper()}\n"
                   for t, _, frame_id, data in traffic)


@pytest.mark.qemu
@pytest.mark.slow
def test_canbusload_exact_on_real_vcan_agrees_with_our_timed_bus(vcan_guest, guest_dir):
    if not (shutil.which("canbusload") and shutil.which("canplayer")):
        if os.environ.get("HIL_REQUIRE_QEMU") == "1":
            pytest.fail("HIL_REQUIRE_QEMU=1 but canbusload/canplayer are missing (Debian package can-utils)")
        pytest.skip("canbusload/canplayer not installed (Debian package can-utils)")
    traffic = contract_traffic()
    log = guest_dir / "contract.log"
    log.write_text(candump_log(traffic))
    out = guest_dir / "load.txt"
    # canbusload binds its socket, then prints a line a second: its first line is the handshake for the replay;
    # after the replay, two more lines hold the last frames.
    script = f"""
set -e
out={shlex.quote(str(out))}
canbusload -e "$HIL_VCAN@{BPS}" > "$out" 2>&1 &
lpid=$!
lines() {{ grep -c @ "$out" || true; }}
i=0
until [ "$(lines)" -ge 1 ]; do i=$((i+1)); [ $i -lt 600 ] || {{ echo "canbusload silent"; exit 9; }}; sleep 0.05; done
canplayer -I {shlex.quote(str(log))} "$HIL_VCAN=can0"
n=$(lines)
i=0
until [ "$(lines)" -ge $((n+2)) ]; do
  i=$((i+1)); [ $i -lt 600 ] || {{ echo "canbusload stopped"; exit 9; }}; sleep 0.05
done
kill $lpid
"""
    result = vcan_guest.run(script, timeout_s=scaled(180))
    assert result.returncode == 0, result.output[-3000:]
    rows = [m.groups() for m in map(LINE.match, out.read_text().splitlines()) if m]
    assert rows, out.read_text()[-2000:]
    seconds = [(int(frames), int(bits), int(pct)) for _, rate, frames, bits, _, pct in rows if int(rate) == BPS]
    bus, snaps = our_bus(traffic)
    st = bus.stats()
    # Every frame and every bit: canbusload counted exactly what our bus sent.
    assert sum(f for f, _, _ in seconds) == st.frames_sent == len(traffic)
    assert sum(b for _, b, _ in seconds) == st.bits_sent
    # The load of each full second of the replay (the first and last are partial), against our bus's load per
    # second of the same traffic. canbusload's seconds fall anywhere in ours: compare with the mean of ours over
    # the replay's whole seconds, which differ from one another by a few bits.
    busy = [(f, b) for f, b, _ in seconds if f]
    full = busy[1:-1]
    assert len(full) >= 3, seconds
    per_cycle = len(traffic) // CYCLES
    assert all(abs(f - 100 * per_cycle) <= per_cycle for f, _ in full), \
        f"the replay did not keep 100 cycles a second in the guest: {full}"
    ours = [snaps[s + 1].load_pct(snaps[s]) for s in range(CYCLES * CYCLE_NS // S)]
    mean_ours = sum(ours) / len(ours)
    assert max(ours) - min(ours) < 0.1, ours
    for _, bits in full:
        theirs = 100.0 * bits / BPS
        assert abs(theirs - mean_ours) <= 0.5, (theirs, mean_ours, full)
    print(f"canbusload -e per full second {[round(100.0 * b / BPS, 3) for _, b in full]} %, our bus "
          f"{mean_ours:.3f} % ({st.bits_sent} bits, {st.frames_sent} frames each); guest job {result.total_s:.1f} s")
