"""An independent reference for the timed bus's measured load: can-utils' `canbusload -e` (exact stuffing) on a
real vcan in the test run's QEMU guest (tests/qemu_guest.py), fed the same frames.

The frames: five seconds of the contract, generated from the DBC (hil.exchange's deterministic signal patterns,
the codec's counters and CRCs): every 10 ms the plant's seven frames, and 2 ms later the controller's four. In the
guest `canplayer` replays them onto the job's vcan with their timing while `canbusload -e IFACE@500000` counts
each second's frames and bits (canframelen.c's CFL_EXACT, 3-bit intermission included). Here the same frames go
into hil.core.canbus's TimedBus at 500 kbit/s in simulated time, and its stats give the load over whole seconds.
Checked: every frame and every bit canbusload counted is what our bus sent, in all and second by second (each of
its seconds holds the replay's next frames), and canbusload's load over the replay's full seconds is our bus's
measured load within 0.5 percentage points. canbusload and canplayer come from
Debian's can-utils on this machine (the guest runs on its root); skipped without QEMU or can-utils unless
HIL_REQUIRE_QEMU=1 (CI).
"""

from __future__ import annotations

import itertools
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


def our_bus(traffic) -> tuple[TimedBus, dict[int, object], list[int]]:
    """The frames through our timed bus in simulated time: the bus, its stats at every whole second, and its count
    of bits sent after each frame it delivered (in the order it delivered them)."""
    bus = TimedBus(BPS)
    nodes = {name: bus.add_node(name) for name in ("plant", "controller")}
    snapshots, cumulative = {}, []

    def advance(t_ns: int) -> None:
        if any(ev.kind == "tx_done" for ev in bus.advance(t_ns)):   # one frame at most: events come one by one
            cumulative.append(bus.stats().bits_sent)

    def run_until(t_ns: int) -> None:
        """Event by event up to t_ns, with a snapshot at each whole second on the way."""
        while True:
            nxt = bus.next_event_ns()
            last = nxt is None or nxt > t_ns
            upto = t_ns if last else nxt
            for s in range(len(snapshots), upto // S + 1):
                advance(s * S)
                snapshots[s] = bus.stats()
            advance(upto)
            if last:
                return

    for t, sender, frame_id, data in traffic:
        run_until(t)
        assert bus.submit(nodes[sender], Frame(frame_id, dlc=len(data), data=data), t)
    run_until((traffic[-1][0] // S + 1) * S)
    return bus, snapshots, cumulative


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
    bus, snaps, cumulative = our_bus(traffic)
    st = bus.stats()
    # Every frame and every bit: canbusload counted exactly what our bus sent.
    assert sum(f for f, _, _ in seconds) == st.frames_sent == len(cumulative) == len(traffic)
    assert sum(b for _, b, _ in seconds) == st.bits_sent
    # Second by second too: vcan keeps the frames' order, so each of canbusload's seconds holds the next frames of
    # the replay, and their bits are our bus's bits for those same frames.
    edges = [0]
    for frames, _, _ in seconds:
        edges.append(edges[-1] + frames)
    ours_bits = [0, *cumulative]
    assert [b for _, b, _ in seconds] == [ours_bits[hi] - ours_bits[lo] for lo, hi in itertools.pairwise(edges)]
    # The load: canbusload's over the full seconds of the replay (the first and last are partial) against our
    # bus's measured load per second of the same traffic. The guest's seconds hold 98-101 cycles each (its timer
    # and the replay's pace under emulation), so the mean over them is compared; each second is printed.
    full = [b for f, b, _ in seconds if f][1:-1]
    assert len(full) >= 3, seconds
    theirs = 100.0 * sum(full) / (len(full) * BPS)
    ours = [snaps[s + 1].load_pct(snaps[s]) for s in range(CYCLES * CYCLE_NS // S)]
    mean_ours = sum(ours) / len(ours)
    assert max(ours) - min(ours) < 0.1, ours
    assert abs(theirs - mean_ours) <= 0.5, (theirs, mean_ours, seconds)
    each = [round(100.0 * b / BPS, 2) for b in full]
    print(f"canbusload -e {theirs:.3f} % over {len(full)} full seconds (each {each} %), our timed bus "
          f"{mean_ours:.3f} % (per second {[round(x, 3) for x in ours]} %); {st.frames_sent} frames, "
          f"{st.bits_sent} bits on both; guest job {result.total_s:.1f} s")
