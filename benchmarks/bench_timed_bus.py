"""Delivery on the timed local bus against its model, beside the instant bus in the same run: a sender process
puts bursts of 8-byte frames on the bus every 5 ms (about 30 % load at 500 kbit/s), a receiver takes them, and
the broker's frame trace says when each frame ended on the wire in the model and when the broker woke to hand
it on.

- broker wake-up lateness: when the broker handed a frame on, after its model end of frame (timed bus, from the
  trace); on the instant bus, after the sender's stamp in the frame (its model end: no wire time);
- client receive time: when the receiver had the frame, after the same model end time;
- the broker's CPU share of one core over the run (/proc/PID/stat).

Targets (printed, not asserted): delivery p99 <= 100 us (the broker handing the frame on after its model end of
frame: the bus's part; a client's receive adds that process's own wake-up, printed beside it), broker <= 15 % of
one core.

    python benchmarks/bench_timed_bus.py [--seconds S] [--bitrate BPS]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from hil import busctl, localbus
from hil.bus import LocalBrokerProcess, send_burst
from hil.core.canframe import Frame, frame_length_bits
from hil.timing import realtime_setup

BURST = 6                 # frames every PERIOD_NS: 1200 frames/s, about 30 % of 500 kbit/s at exact stuffing
PERIOD_NS = 5_000_000
IDS = tuple(range(0x100, 0x100 + BURST))
TARGET_P99_US = 100.0
TARGET_CPU_PCT = 15.0


def _realtime() -> None:
    for notice in realtime_setup().notices:
        print(f"  ({notice})", file=sys.stderr)


def send(channel: str, seconds: float) -> int:
    """The sender: BURST frames every PERIOD_NS on absolute deadlines, each stamped with its send time (ns)."""
    _realtime()
    bus = localbus.LocalBus(channel, node_name="sender")
    print("READY", flush=True)
    sys.stdin.readline()   # go
    t = time.monotonic_ns()
    end = t + int(seconds * 1e9)
    refused = 0
    while t < end:
        t += PERIOD_NS
        wait = t - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        stamp = time.monotonic_ns().to_bytes(8, "little")
        refused += send_burst(bus, [can.Message(arbitration_id=i, data=stamp, is_extended_id=False) for i in IDS])
    deadline = time.monotonic() + 5
    while bus.inflight and time.monotonic() < deadline:   # the last burst on the wire before the node leaves
        bus.recv(0.01)
    bus.shutdown()
    print(json.dumps({"refused": refused}), flush=True)
    return 0


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(bitrate: int, seconds: float, folder: str) -> dict:
    channel = f"{folder}/bus-{bitrate}.sock"
    broker = LocalBrokerProcess(channel, bitrate_bps=bitrate)
    sender = None
    try:
        rx = localbus.LocalBus(channel, node_name="receiver")
        sender = subprocess.Popen([sys.executable, __file__, "--role", "send", "--channel", channel, "--seconds",
                                   str(seconds)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert sender.stdout.readline().strip() == "READY"
        if bitrate:
            busctl.trace(channel, start=True)
        cpu0, wall0 = cpu_s(broker.pid), time.monotonic()
        sender.stdin.write("go\n")
        sender.stdin.flush()
        got = []   # (receive ns, wire_ns, stamp ns, frame)
        while time.monotonic() - wall0 < seconds + 30:
            msg = rx.recv(0.05)
            if msg is None:
                if sender.poll() is not None:
                    break
                continue
            data = bytes(msg.data)
            got.append((time.monotonic_ns(), msg.wire_ns, int.from_bytes(data, "little"),
                        Frame(msg.arbitration_id, dlc=8, data=data)))
        cpu = (cpu_s(broker.pid) - cpu0) / (time.monotonic() - wall0)
        trace = busctl.trace(channel, stop=True) if bitrate else None
        stats = busctl.stats(channel, window_ms=min(seconds * 1000, 60_000)) if bitrate else None
        rx.shutdown()
    finally:
        if sender is not None and sender.poll() is None:
            sender.kill()
            sender.wait(10)
        broker.close()
    recv_ns = np.asarray([g[0] for g in got], dtype=np.int64)
    wire_ns = np.asarray([g[1] for g in got], dtype=np.int64)
    stamp = np.asarray([g[2] for g in got], dtype=np.int64)
    if bitrate:
        relay = np.asarray(trace["t_relay_ns"], dtype=np.int64) - np.asarray(trace["t_end_ns"], dtype=np.int64)
        end_ns = wire_ns                         # the model's end of frame, as every record carries it
        load = stats["load_pct"]
    else:
        relay = wire_ns - stamp                  # the instant broker stamps its relay time
        end_ns = stamp
        load = 100.0 * sum(frame_length_bits(g[3]) for g in got) / (500_000 * seconds)
    return {"bitrate": bitrate, "frames": len(got), "broker_late_us": relay / 1e3,
            "receive_late_us": (recv_ns - end_ns) / 1e3, "cpu_pct": 100.0 * cpu, "load_pct": load}


def pct(v: np.ndarray, q: float) -> float:
    return float(np.percentile(v, q)) if len(v) else float("nan")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds per bus (default 10)")
    p.add_argument("--bitrate", type=int, default=500_000, help="the timed bus's bit rate (default 500000)")
    p.add_argument("--role", choices=["bench", "send"], default="bench", help=argparse.SUPPRESS)
    p.add_argument("--channel", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.role == "send":
        return send(a.channel, a.seconds)
    _realtime()
    with tempfile.TemporaryDirectory() as folder:
        timed, instant = run(a.bitrate, a.seconds, folder), run(0, a.seconds, folder)
    print(f"{BURST} frames every {PERIOD_NS / 1e6:g} ms for {a.seconds:g} s per bus; load {timed['load_pct']:.1f} % "
          f"(exact, timed bus at {a.bitrate} bit/s)")
    print(f"{'':38}{'timed':>12}{'instant':>12}{'ratio':>9}")
    rows = []
    for key, name in (("broker_late_us", "broker wake-up after model end (us)"),
                      ("receive_late_us", "client receive after model end (us)")):
        for q in (50, 99):
            rows.append((f"{name[:-5]} p{q} (us)", pct(timed[key], q), pct(instant[key], q)))
    rows.append(("broker CPU (% of one core)", timed["cpu_pct"], instant["cpu_pct"]))
    rows.append(("frames received", timed["frames"], instant["frames"]))
    for name, t, i in rows:
        ratio = t / i if i else float("nan")
        print(f"{name:38}{t:12.1f}{i:12.1f}{ratio:9.2f}")
    p99, rx99 = pct(timed["broker_late_us"], 99), pct(timed["receive_late_us"], 99)
    cpu = timed["cpu_pct"]
    print(f"targets: delivery (the broker hands the frame on) p99 <= {TARGET_P99_US:g} us: {p99:.1f} us "
          f"({'met' if p99 <= TARGET_P99_US else 'missed'}); broker <= {TARGET_CPU_PCT:g} % of a core: {cpu:.1f} % "
          f"({'met' if cpu <= TARGET_CPU_PCT else 'missed'})")
    print(f"(a client's receive adds its own wake-up: p99 {rx99:.1f} us after the model's end of frame, "
          f"{rx99 / pct(instant['receive_late_us'], 99):.2f} of the instant bus's after the sender's stamp)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
