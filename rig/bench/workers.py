"""The bench's helper processes, each run as ``python -m rig.bench.workers ROLE ...`` and started and stopped by
the runner (rig.bench.run): a CPU hog, a bus flood, a pyxcp DAQ master, the duty-cycled babbler, the ping pair of
the bare transport round trip, the Python reference loop and the headless browser on the dashboard. Each prints
READY when it is ready (the reference loop none) and its result as one JSON line at the end."""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from hil import latency as L
from rig.bench.plan import (
    BABBLE_HIGH_ID,
    BABBLE_HIGH_MS,
    BABBLE_LOW_ID,
    BABBLE_LOW_MS,
    BABBLE_PERIOD_MS,
    BITRATE_BPS,
    FIFO_PRIORITY,
    FLOOD_IDS,
    INTERVAL_US,
    PING_BACK_IDS,
    PING_OUT_IDS,
    PING_WARMUP,
)
from rig.browser import CHROMIUM, CHROMIUM_FLAGS


def _stop_flag() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _rt(no_rt: bool, role: str) -> None:
    if no_rt:
        return
    from hil.timing import realtime_setup  # why: start-up time (a worker without real time skips it)

    setup = realtime_setup(fifo_priority=FIFO_PRIORITY)
    for notice in setup.notices:
        print(f"{role}: {notice}", file=sys.stderr, flush=True)


def _open(a):
    from hil.bus import BusConfig, open_bus  # why: start-up time (the hog and the reference loop need no bus)

    return open_bus(BusConfig(backend=a.bus, channel=a.channel, hub_port=a.hub_port, autostart_hub=False,
                              bitrate_bps=a.bitrate if a.bus == "local" else None))


def hog(a) -> int:
    print("READY", flush=True)
    x = 0
    while True:  # stopped by SIGTERM (default action)
        x += 1


def flood(a) -> int:
    """cangen-like: 8-byte frames on 0x700-0x7DF, paced to `--pct` of the bit rate (worst-case frame length; the
    instant bus: of 500 kbit/s). Frames the transmit queue refuses (ENOBUFS) are counted and sent again later."""
    import can  # why: start-up time (the hog and the reference loop need no bus)

    from hil.bus import send_burst  # why: as above

    stop = _stop_flag()
    bitrate = a.bitrate or BITRATE_BPS
    rate = a.pct / 100.0 * bitrate / L.frame_bits_worst(8)
    sent = dropped = refused = 0
    with _open(a) as h:
        print("READY", flush=True)
        t0 = time.monotonic()
        try:
            while not stop.is_set():
                due = int((time.monotonic() - t0) * rate) - sent - dropped
                if due > 0.05 * rate + 10:  # more than 50 ms behind (a stall): drop the backlog, as cangen does
                    dropped += due
                    due = 0
                if due > 0:
                    msgs = [can.Message(arbitration_id=FLOOD_IDS[(sent + k) % len(FLOOD_IDS)],
                                        data=(sent + k).to_bytes(8, "little"), is_extended_id=False)
                            for k in range(due)]
                    n_refused = send_burst(h.bus, msgs)
                    sent += due - n_refused
                    refused += n_refused
                stop.wait(0.001)
        except Exception as exc:  # the bus went away under us: report what was sent
            print(f"flood: {exc}", file=sys.stderr, flush=True)
        duration = time.monotonic() - t0
    print(json.dumps({"frames": sent, "refused_enobufs": refused, "dropped_backlog": dropped,
                      "duration_s": round(duration, 6), "bitrate_bps": bitrate,
                      "rate_fps": round(sent / duration, 3) if duration > 0 else 0.0,
                      "achieved_pct": round(100.0 * sent * L.frame_bits_worst(8) / (bitrate * duration), 4)
                      if duration > 0 else 0.0}), flush=True)
    return 0


def _pyxcp_config(a, folder: str) -> str:
    """A pyxcp_conf.py for the stack's bus (the README's "Calibrate with an XCP tool")."""
    interface = {"local": "hil_local", "socketcan": "socketcan"}[a.bus]   # the hub: refused by the runner
    channel = a.channel
    path = Path(folder) / "pyxcp_conf.py"
    path.write_text(f"c = get_config()  # noqa: F821\nc.Transport.layer = 'CAN'\nc.Transport.timeout = 2.0\n"
                    f"c.Transport.Can.interface = {interface!r}\nc.Transport.Can.channel = {channel!r}\n"
                    "c.Transport.Can.can_id_master = 0x7E0\nc.Transport.Can.can_id_slave = 0x7E1\n"
                    "c.Transport.Can.bitrate = 500000\n")
    return str(path)


def daq(a) -> int:
    """A pyxcp master on the stack's controller: the largest DAQ list of its measurements (one per DTO) that the
    controller's bus budget admits (a larger one is refused with ERR_DAQ_CONFIG), sampled every cycle until
    stopped; prints how many signals and samples."""
    from pyxcp import config as pyxcp_config  # why: pyxcp only in this worker
    from pyxcp.daq_stim import DaqList, DaqOnlinePolicy  # why: as above
    from pyxcp.master import Master  # why: as above
    from pyxcp.master.errorhandler import SystemExit as PyxcpSystemExit  # why: as above

    from controller_svc.params.store import parameter_specs  # why: the controller's memory map only here
    from controller_svc.xcp.core.memory import MemoryMap  # why: as above

    class Count(DaqOnlinePolicy):
        samples = 0

        def initialize(self):
            pass

        def finalize(self):
            pass

        def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
            self.samples += 1

    stop = _stop_flag()
    kinds = {"f32": "F32", "u32": "U32", "i32": "I32"}
    meas = [e for e in MemoryMap(parameter_specs()).meas if e.type in kinds]
    with tempfile.TemporaryDirectory() as folder:
        app = pyxcp_config.PyXCP()
        app.initialize(["pyxcp", "-c", _pyxcp_config(a, folder), "--log_level", "ERROR"])
        app.start()
        pyxcp_config.set_application(app)
        for n in range(min(a.n, len(meas)), 0, -1):
            policy = Count([DaqList(name="bench", event_num=0, stim=False, enable_timestamps=True, priority=0,
                                    prescaler=1, measurements=[(e.name, e.address, 0, kinds[e.type])
                                                               for e in meas[:n]])])
            with Master(app.transport.layer, config=app, policy=policy) as x:
                x.connect()
                x.getCommModeInfo()
                try:
                    policy.setup()
                    policy.start()
                except PyxcpSystemExit:   # ERR_DAQ_CONFIG: beyond the budget; one signal fewer
                    x.disconnect()
                    continue
                print(f"READY {n} signals", flush=True)
                t0 = time.monotonic()
                while not stop.wait(0.2):
                    pass
                policy.stop()
                x.disconnect()
                seconds = time.monotonic() - t0
                print(json.dumps({"signals": n, "samples": policy.samples, "seconds": round(seconds, 3),
                                  "names": [e.name for e in meas[:n]]}), flush=True)
                return 0
    print("daq: the controller admitted no DAQ list", file=sys.stderr, flush=True)
    return 1


def babble(a) -> int:
    """The duty-cycled babbler: every BABBLE_PERIOD_MS the broker's babble fault (hil.busctl) on BABBLE_HIGH_ID
    (above every contract ID in priority) for BABBLE_HIGH_MS and on BABBLE_LOW_ID (below them) for BABBLE_LOW_MS,
    so the bus is never held for long; counts the babbles asked for."""
    from hil import busctl  # why: start-up time (only this worker talks to the broker's control socket)

    stop = _stop_flag()
    period_ns = int(BABBLE_PERIOD_MS * 1e6)
    count = refused = 0
    next_t = time.monotonic_ns()
    while not stop.is_set():
        for can_id, ms in ((BABBLE_HIGH_ID, BABBLE_HIGH_MS), (BABBLE_LOW_ID, BABBLE_LOW_MS)):
            try:
                busctl.fault(a.channel, "babble", id=can_id, duration_ms=ms)
            except busctl.BusCtlError as exc:
                refused += 1
                if not count:
                    print(f"babble: {exc}", file=sys.stderr, flush=True)
                    return 1
        count += 1
        if count == 1:
            print("READY", flush=True)
        next_t += period_ns
        wait = next_t - time.monotonic_ns()
        if wait > 0:
            stop.wait(wait / 1e9)
        else:
            next_t = time.monotonic_ns()   # behind (a stall): no catching up, the babble stays duty-cycled
    print(json.dumps({"babbles": count, "refused": refused, "period_ms": BABBLE_PERIOD_MS,
                      "high": {"id": f"0x{BABBLE_HIGH_ID:03X}", "ms": BABBLE_HIGH_MS},
                      "low": {"id": f"0x{BABBLE_LOW_ID:03X}", "ms": BABBLE_LOW_MS}}), flush=True)
    return 0


def echo(a) -> int:
    """Answers each ping (a frame on 0x12F) with data[0] frames on the controller's IDs, CTRL_STATUS last."""
    import can  # why: start-up time (the hog and the reference loop need no bus)

    from hil.bus import send_burst  # why: as above

    stop = _stop_flag()
    _rt(a.no_rt, "echo")
    with _open(a) as h:
        print("READY", flush=True)
        while not stop.is_set():
            msg = h.bus.recv(0.2)
            if msg is None or msg.arbitration_id != PING_OUT_IDS[-1]:
                continue
            data = bytes(msg.data)
            if data[1] == 0xFF:
                break
            n_back = max(1, min(data[0], len(PING_BACK_IDS)))
            send_burst(h.bus, [can.Message(arbitration_id=i, data=data, is_extended_id=False)
                               for i in PING_BACK_IDS[-n_back:]])
    return 0


def ping(a) -> int:
    """`--n` round trips per burst shape (1 out / 1 back, 7 out / 4 back), one every 10 ms on absolute
    deadlines, after PING_WARMUP unrecorded ones; prints the round trips (ns) as JSON."""
    import can  # why: start-up time (the hog and the reference loop need no bus)

    from hil.bus import send_burst  # why: as above

    _rt(a.no_rt, "ping")
    result = {"lost": 0}
    period = INTERVAL_US * 1000
    with _open(a) as h:
        bus = h.bus
        for name, n_out, n_back in (("1x1", 1, 1), ("7x4", len(PING_OUT_IDS), len(PING_BACK_IDS))):
            rtts = []
            next_t = time.monotonic_ns() + period
            for i in range(PING_WARMUP + a.n):
                wait = next_t - time.monotonic_ns()
                if wait > 0:
                    time.sleep(wait / 1e9)
                next_t += period
                seq = i.to_bytes(4, "little")
                data = bytes([n_back, 0]) + seq + b"\0\0"
                msgs = [can.Message(arbitration_id=fid, data=data, is_extended_id=False)
                        for fid in PING_OUT_IDS[-n_out:]]
                t0 = time.monotonic_ns()
                send_burst(bus, msgs)
                end = t0 + 1_000_000_000
                rtt = None
                while (left := end - time.monotonic_ns()) > 0:
                    msg = bus.recv(left / 1e9)
                    if msg is not None and msg.arbitration_id == PING_BACK_IDS[-1] and bytes(msg.data)[2:6] == seq:
                        rtt = time.monotonic_ns() - t0
                        break
                if rtt is None:
                    result["lost"] += 1
                elif i >= PING_WARMUP:
                    rtts.append(rtt)
            result[f"rtt_{name}_ns"] = rtts
        send_burst(bus, [can.Message(arbitration_id=PING_OUT_IDS[-1], data=bytes([1, 0xFF, 0, 0, 0, 0, 0, 0]),
                                     is_extended_id=False)])
    print(json.dumps(result), flush=True)
    return 0


def pyref(a) -> int:
    """The Python reference loop: absolute deadlines every `--interval-us`, sleep, wake-up lateness (ns); like
    cyclictest, the periods a stall swallowed are skipped. Writes the lateness values as a JSON list."""
    _rt(a.no_rt, "pyref")

    period = a.interval_us * 1000
    lat = []
    gc.disable()
    start = time.monotonic_ns()
    next_t = start + period
    now = start
    for _ in range(a.n):
        wait = next_t - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        now = time.monotonic_ns()
        lat.append(now - next_t)
        next_t += period
        if now >= next_t:
            next_t += ((now - next_t) // period + 1) * period
    # The loop's own window: the runner measures the stack over it (the interpreter's start-up is not in it).
    Path(a.out).write_text(json.dumps({"start_ns": start, "end_ns": now, "lateness_ns": lat}))
    print(json.dumps({"samples": len(lat)}), flush=True)
    return 0


def browser(a) -> int:
    """Headless Chromium on the dashboard's page until stopped; prints READY once live telemetry is drawn, and at
    the end how often the page rendered (requestAnimationFrame per second), so an idle tab cannot pass for load."""
    from playwright.sync_api import sync_playwright  # why: start-up time (only the browser worker drives one)

    stop = _stop_flag()
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                    args=list(CHROMIUM_FLAGS), viewport={"width": 1500, "height": 950})
        page = ctx.new_page()
        page.goto(a.url, wait_until="domcontentloaded")
        page.wait_for_selector("canvas", timeout=90_000)
        page.wait_for_function("document.querySelector('#hil-status') !== null", timeout=90_000)
        page.evaluate("window.__hilFrames = 0; (function f() { window.__hilFrames++; requestAnimationFrame(f); })()")
        t0 = time.monotonic()
        print("READY", flush=True)
        while not stop.is_set():
            page.wait_for_timeout(200)
        frames = page.evaluate("window.__hilFrames")
        elapsed = time.monotonic() - t0
        ctx.close()
    print(json.dumps({"frames": frames, "seconds": round(elapsed, 3),
                      "fps": round(frames / elapsed, 2) if elapsed > 0 else 0.0}), flush=True)
    return 0


WORKERS = {"browser": browser, "hog": hog, "flood": flood, "daq": daq, "babble": babble, "echo": echo, "ping": ping,
           "pyref": pyref}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rig.bench.workers", description="hil bench's helper processes.")
    p.add_argument("role", choices=sorted(WORKERS))
    p.add_argument("--bus", default="local")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--hub-port", type=int, default=54701)
    p.add_argument("--pct", type=float, default=50.0)
    p.add_argument("--bitrate", type=int, default=BITRATE_BPS)
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--interval-us", type=int, default=INTERVAL_US)
    p.add_argument("--out")
    p.add_argument("--url")
    p.add_argument("--no-rt", action="store_true")
    a = p.parse_args(argv)
    return WORKERS[a.role](a)


if __name__ == "__main__":
    sys.exit(main())
