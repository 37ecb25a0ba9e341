"""Recording benchmark: the recorder's CPU at full session rate, replay-to-bus timing, replay/export speed.

1. **Recorder CPU.** The real stack (`hil up --bus local`, with the dashboard, the default HDLC repeating)
   and `hil record` on the same bus and Zenoh mesh, each its own process. After a warm-up, the recorder's
   CPU (psutil user+system of its PID) over `--duration` seconds as % of one core, beside the dashboard
   process's share in the same window (the reference; the plant and the controller are shown too).
   Target: recorder <= 10 % of one core.
2. **Replay --to bus timing.** A recording (the in-process closed loop, `--replay-seconds` long) replayed at
   1x onto a local bus; a second process timestamps every arrival. Reported: the inter-frame interval error
   against the recording (p50/p99/max of |received interval - recorded interval|), beside the bare local-bus
   one-frame latency (sender to that same reader, same run: the floor any replayer sees) and the
   replayer's own late-send figures. Target: interval error p99 <= 1 ms.
3. **Speed (x real time)** over the same recording: mcap's own StreamReader (the reference), our
   `reader.read`, `replay --to bus` at full speed, `hil export --format candump` and `--format csv`, and
   `replay --to controller`; a step that is not built yet is skipped with a note. Target: >= 50x.

Every process started here is stopped by its PID in `finally` blocks (SIGINT to `hil up`, which stops its
children; SIGTERM, then SIGKILL, to the recorder). Zenoh runs on a free loopback port range
(HIL_ZENOH_BASE_PORT) and the bus on a channel of its own, so a stack already running is not disturbed.

    .venv/bin/python benchmarks/bench_recorder.py [--duration 20] [--warmup 5] [--replay-seconds 10] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.telemetry.session import free_base_port  # noqa: E402

PING_ID = 0x1FFFFFFF   # extended: never in a recording of the contract
PINGS = 300

READER = r"""
import json, struct, sys, time
import can
bus = can.Bus(interface="hil_local", channel=CHANNEL)
print("READY", flush=True)
t, ids, lat = [], [], []
clock = time.perf_counter_ns
while len(t) + len(lat) < EXPECT:
    msg = bus.recv(IDLE_S)
    now = clock()
    if msg is None:
        break
    if msg.is_extended_id and msg.arbitration_id == PING_ID:
        lat.append(now - struct.unpack("<q", bytes(msg.data))[0])
    else:
        t.append(now)
        ids.append(msg.arbitration_id)
bus.shutdown()
print(json.dumps({"t": t, "ids": ids, "lat": lat}), flush=True)
"""


# ---------------------------------------------------------------------------------------------- helpers
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_range(n: int) -> int:
    return free_base_port(n)


def pct_ms(values_ns, qs=(50, 99)) -> list[float]:
    a = np.asarray(values_ns, float) / 1e6
    return [float(x) for x in np.percentile(a, qs)] + [float(a.max())]


def fmt3(p50: float, p99: float, mx: float) -> str:
    return f"p50 {p50:7.3f}  p99 {p99:7.3f}  max {mx:7.3f} ms"


class Proc:
    """A child process whose output lines are collected by a thread."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str]):
        self.name = name
        self.proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, marker: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < deadline:
            for line in self.lines[seen:]:
                if marker in line:
                    return line
            seen = len(self.lines)
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        tail = "\n".join(self.lines[-25:])
        raise RuntimeError(f"{self.name} did not print {marker!r} (exit {self.proc.poll()}):\n{tail}")

    def stop(self, sig: int, timeout_s: float) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._thread.join(5)


def cpu_s(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def thread_cpu(proc: psutil.Process) -> dict[int, tuple[str, float]]:
    """CPU seconds per thread: the main thread (the recorder's writer), other Python threads (bus reader, RPC),
    Zenoh's runtime threads (named by Rust)."""
    out = {}
    for t in proc.threads():
        try:
            comm = Path(f"/proc/{proc.pid}/task/{t.id}/comm").read_text().strip()
        except OSError:
            comm = "?"
        kind = "writer (main)" if t.id == proc.pid else ("python threads" if comm.startswith("python") else "zenoh")
        out[t.id] = (kind, t.user_time + t.system_time)
    return out


# --------------------------------------------------------------------------------------- 1. recorder CPU
def bench_recorder_cpu(duration_s: float, warmup_s: float, out_dir: Path) -> Path | None:
    print(f"== 1. recorder CPU at full session rate ({duration_s:g} s window after {warmup_s:g} s warm-up)")
    env = dict(os.environ, HIL_ZENOH_BASE_PORT=str(free_port_range(4)), PYTHONUNBUFFERED="1")
    env.pop("HIL_UP_VERBOSE", None)
    channel = f"benchrec-{os.getpid()}"
    up = rec = None
    files: list[str] = []
    try:
        up = Proc("hil up", [sys.executable, "-m", "hil_cli", "up", "--bus", "local", "--channel", channel,
                             "--port", str(free_port())], env)
        line = up.wait_for("dashboard http", 120)
        children = {" ".join(c.cmdline()): c for c in psutil.Process(up.proc.pid).children(recursive=True)}
        dash = next(p for cmd, p in children.items() if "-m dashboard" in cmd)
        plant = next(p for cmd, p in children.items() if "plant" in cmd and "serve" in cmd)
        ctrl = next(p for cmd, p in children.items() if "controller_svc" in cmd)
        print(f"   stack up: {line.split(': ', 1)[-1]}")
        rec = Proc("hil record", [sys.executable, "-m", "hil_cli", "record", "--bus", "local", "--channel", channel,
                                  "--no-autostart-hub", "--out", str(out_dir)], env)
        rec.wait_for("READY", 60)
        recorder = psutil.Process(rec.proc.pid)
        time.sleep(warmup_s)
        procs = {"recorder": recorder, "dashboard": dash, "plant": plant, "controller": ctrl}
        c0 = {k: cpu_s(p) for k, p in procs.items()}
        th0 = thread_cpu(recorder)
        t0 = time.monotonic()
        time.sleep(duration_s)
        c1 = {k: cpu_s(p) for k, p in procs.items()}
        th1 = thread_cpu(recorder)
        t1 = time.monotonic()
        if rec.proc.poll() is not None or up.proc.poll() is not None:
            raise RuntimeError("a process of the stack exited during the measurement:\n"
                               + "\n".join(rec.lines[-10:] + up.lines[-10:]))
        share = {k: 100.0 * (c1[k] - c0[k]) / (t1 - t0) for k in procs}
        rec.stop(signal.SIGTERM, 30)
        summary = next((json.loads(x) for x in reversed(rec.lines) if x.startswith("{")), None)
        if summary:
            files = summary.get("files", [])
        for k in ("recorder", "dashboard", "plant", "controller"):
            print(f"   {k:<11} {share[k]:6.1f} % of one core")
        groups: dict[str, float] = {}
        for tid, (kind, c) in th1.items():
            groups[kind] = groups.get(kind, 0.0) + 100.0 * (c - th0.get(tid, (kind, 0.0))[1]) / (t1 - t0)
        print("   recorder by thread: " + ", ".join(f"{k} {v:.1f} %" for k, v in sorted(groups.items())))
        verdict = "met" if share["recorder"] <= 10 else "NOT met"
        print(f"   ratio recorder/dashboard (reference): {share['recorder'] / max(share['dashboard'], 0.1):.2f}   "
              f"(target recorder <= 10 % of one core: {verdict})")
        if summary:
            size = sum(Path(f).stat().st_size for f in files if Path(f).exists())
            error = f"; error: {summary['error']}" if summary["error"] else ""
            print(f"   recorder wrote {summary['messages']} messages, dropped {summary['dropped']}, "
                  f"{size / 1e6:.2f} MB in {len(files)} file(s){error}")
        if files:
            _describe_recording(Path(files[0]))
        print(f"   machine load average {os.getloadavg()[0]:.2f} on {psutil.cpu_count()} CPUs")
    finally:
        if rec is not None:
            rec.stop(signal.SIGTERM, 30)
        if up is not None:
            up.stop(signal.SIGINT, 60)
    return Path(files[0]) if files else None


def _describe_recording(path: Path) -> None:
    from hil.recording.tools import summarize

    info = summarize(path)
    raw = next((c for c in info["channels"] if c["topic"] == "/can/raw"), None)
    print(f"   the recording: {info['duration_s']:.1f} s, {info['messages']} messages on "
          f"{len(info['channels'])} channels" + (f", /can/raw at {raw['rate_hz']:.0f} frames/s" if raw else ""))


# ----------------------------------------------------------------------------------- 2. replay timing
def make_recording(out_dir: Path, seconds: float) -> Path:
    from evaluation.runner import RunConfig
    from evaluation.session_sim import record_in_process

    # HDLC at 40 km/h runs about 10 s (at 80 km/h it is over in 5.6 s)
    path, _ = record_in_process(RunConfig(manoeuvre="hdlc", speed_kmh=40), out_dir, max_cycles=int(seconds * 100))
    return path


def bench_replay_timing(path: Path) -> None:
    import can

    from hil.bus import BusConfig, open_bus
    from hil.recording import format as F
    from hil.recording.reader import read
    from hil.recording.replay_bus import replay_to_bus

    docs = [m.json() for m in read(path, topics=[F.RAW_TOPIC])]
    ts, ids = [d["timestamp_ns"] for d in docs], [d["id"] for d in docs]
    span = (ts[-1] - ts[0]) / 1e9
    print(f"== 2. replay --to bus at 1x: {len(ts)} frames over {span:.1f} s, arrivals timestamped by another process")
    channel = f"benchreplay-{os.getpid()}"
    consts = (f"CHANNEL={channel!r}\nEXPECT={PINGS + len(ts)}\nIDLE_S=10.0\nPING_ID={PING_ID}\n")
    cyclic = _start_cyclictest(PINGS * 0.002 + span + 2.0)
    with open_bus(BusConfig(backend="local", channel=channel)) as handle:
        reader = subprocess.Popen([sys.executable, "-c", consts + READER], cwd=ROOT, stdout=subprocess.PIPE,
                                  stdin=subprocess.DEVNULL, text=True)
        try:
            assert reader.stdout.readline().strip() == "READY", "reader did not start"
            # Reference: one frame, this process to the reader, at 2 ms spacing (the bare bus latency).
            nxt = time.perf_counter_ns()
            for _ in range(PINGS):
                nxt += 2_000_000
                while time.perf_counter_ns() < nxt - 300_000:
                    time.sleep(0.0002)
                while time.perf_counter_ns() < nxt:
                    pass
                handle.bus.send(can.Message(arbitration_id=PING_ID, is_extended_id=True,
                                            data=struct.pack("<q", time.perf_counter_ns())))
            stats = replay_to_bus(path, handle.bus, speed=1.0)
            out, _ = reader.communicate(timeout=60)
        finally:
            if reader.poll() is None:
                reader.kill()
                reader.wait(10)
            cyclic_res = _finish_cyclictest(cyclic)
    res = json.loads(out.strip().splitlines()[-1])
    rx = np.asarray(res["t"], np.int64)
    if len(rx) != len(ts) or res["ids"] != ids:
        print(f"   WARNING: received {len(rx)} of {len(ts)} frames"
              f"{'' if res['ids'] == ids[:len(rx)] else ', in another order'}")
    n = min(len(rx), len(ts))
    rec = np.asarray(ts[:n], np.int64)
    err = np.abs(np.diff(rx[:n]) - np.diff(rec))
    sched = (rx[:n] - rx[0]) - (rec - rec[0])
    lat = pct_ms(res["lat"])
    ierr = pct_ms(err)

    def row(label: str, figures, note: str = "") -> None:
        print(f"   {label:<60} {fmt3(*figures)}{'  ' + note if note else ''}")

    row("reference: bare local-bus frame latency (sender -> reader)", lat, f"(n={len(res['lat'])})")
    if isinstance(cyclic_res, str):
        print(f"   reference: cyclictest not run ({cyclic_res})")
    else:
        row("reference: cyclictest, 1 ms timer wake-up, same window", cyclic_res[:3], f"(n={cyclic_res[3]})")
    row("replay: |inter-frame interval error| vs the recording", ierr, f"(n={len(err)})")
    row(f"replay: arrival vs recorded schedule (drift {(sched[-1] - sched[0]) / 1e6:+.3f} ms end to end)",
        pct_ms(np.abs(sched - np.median(sched))))
    row("replay: its own send lateness", (stats.late_p50_ms, stats.late_p99_ms, stats.late_max_ms),
        f"({stats.late_over_1ms} frames > 1 ms late)")
    ratios = f"ratio interval-error p99 / bus-latency p99: {ierr[1] / max(lat[1], 1e-6):.2f}"
    if not isinstance(cyclic_res, str):
        ratios += f", / cyclictest p99: {ierr[1] / max(cyclic_res[1], 1e-6):.2f}"
    print(f"   {ratios}   (target interval error p99 <= 1 ms: {'met' if ierr[1] <= 1.0 else 'NOT met'}); "
          f"replay took {stats.duration_s:.2f} s for {stats.recorded_s:.2f} s recorded")


def _start_cyclictest(seconds: float):
    """cyclictest (rt-tests) beside the replay: how late a C timer loop wakes on this machine meanwhile."""
    import shutil

    exe = shutil.which("cyclictest")
    if exe is None:
        return "not installed (Debian rt-tests)"
    return subprocess.Popen([exe, "-q", "-m", "-i", "1000", "-h", "20000", "-D", f"{max(1, round(seconds))}"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, text=True)


def _finish_cyclictest(proc) -> tuple[float, float, float, int] | str:
    """(p50, p99, max in ms, samples) from cyclictest's histogram, or why not."""
    if isinstance(proc, str):
        return proc
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        return "did not finish"
    hist, mx, overflow = [], 0, 0
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0].isdigit() and parts[1].isdigit():
            hist.append((int(parts[0]), int(parts[1])))
        elif line.startswith("# Max Latencies:"):
            mx = int(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
    n = sum(c for _, c in hist) + overflow
    if not n:
        return f"no samples (exit {proc.returncode})"

    def q(frac: float) -> float:
        rank, seen = frac * n, 0
        for us, c in hist:
            seen += c
            if seen >= rank:
                return us / 1000
        return mx / 1000

    return q(0.5), q(0.99), mx / 1000, n


# --------------------------------------------------------------------------------------------- 3. speed
def _best_of(fn, n: int) -> float:
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_speed(path: Path, out_dir: Path, live: Path | None) -> None:
    from mcap.stream_reader import StreamReader

    from hil.bus import BusConfig, open_bus
    from hil.recording import format as F
    from hil.recording.reader import read, scan
    from hil.recording.replay_bus import replay_to_bus

    info = scan(path)
    span_s = _span_s(path)
    size = path.stat().st_size
    print(f"== 3. speed over a {span_s:.1f} s recording ({info.messages} messages, {size / 1e6:.2f} MB), "
          "x real time (target >= 50x)")

    def mcap_raw():
        with open(path, "rb") as fh:
            for _ in StreamReader(fh, skip_magic=False, validate_crcs=True).records:
                pass

    def hil_read():
        for _ in read(path):
            pass

    def hil_read_raw_json():
        for m in read(path, topics=[F.RAW_TOPIC]):
            m.json()

    ref = _best_of(mcap_raw, 3)
    rows = [("reference: mcap StreamReader, every record", ref)]
    rows.append(("reader.read, every message", _best_of(hil_read, 3)))
    rows.append(("reader.read /can/raw + JSON decode", _best_of(hil_read_raw_json, 3)))

    with open_bus(BusConfig(backend="local", channel=f"benchspeed-{os.getpid()}")) as h:
        t0 = time.perf_counter()   # the whole call: its read-ahead before the first send counts too
        replay_to_bus(path, h.bus, speed=1000.0)
        rows.append(("replay --to bus --speed 1000 (flat out)", time.perf_counter() - t0))
    notes = []
    steps = [(f"export --format {fmt}", _export_args(path, fmt, out_dir / f"export.{fmt}"), "hil.recording.export")
             for fmt in ("candump", "csv")]
    steps.append(("replay --to controller", _replay_args(path), "evaluation.replay"))
    for name, build, module in steps:
        t, note = _timed_cli(build, module)
        if t is not None:
            rows.append((name, t))
        else:
            notes.append(f"{name}: {note}")
    for name, t in rows:
        x = span_s / t
        flag = "" if name.startswith(("reference", "replay --to bus")) or x >= 50 else "   (target NOT met)"
        print(f"   {name:<44} {t * 1e3:9.1f} ms  {x:8.1f}x real time  ratio {ref / t:5.2f} to the reference{flag}")
    for note in notes:
        print(f"   skipped {note}")
    if live is not None and live.exists():
        live_span = _span_s(live)
        def read_live():
            for _ in read(live):
                pass

        t = _best_of(read_live, 1)
        print(f"   the live recording of part 1 ({live_span:.1f} s, {live.stat().st_size / 1e6:.2f} MB, "
              f"with telemetry): reader.read {live_span / t:.1f}x real time")


def _span_s(path: Path) -> float:
    from hil.recording import format as F
    from hil.recording.reader import read

    first = last = None
    for m in read(path, topics=[F.RAW_TOPIC]):
        first = m.log_time_ns if first is None else first
        last = m.log_time_ns
    return (last - first) / 1e9 if first is not None else 0.0


def _export_args(path: Path, fmt: str, output: Path):
    def build():
        from hil.recording import export

        ap = argparse.ArgumentParser()
        export.add_arguments(ap)
        return export.run, ap.parse_args([str(path), "--format", fmt, "-o", str(output)])
    return build


def _replay_args(path: Path):
    def build():
        from evaluation import replay  # missing until the lead has written it
        from hil_cli import replay as cli

        ap = argparse.ArgumentParser()
        cli.add_arguments(ap)
        return replay.run, ap.parse_args([str(path), "--to", "controller"])
    return build


def _timed_cli(build, what: str) -> tuple[float | None, str]:
    """Time `run(args)` once (its own output swallowed); (None, why) when it is not built yet or fails."""
    try:
        run, args = build()
    except ImportError as exc:
        return None, f"{what} is not there yet ({exc})"
    sink = io.StringIO()
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # also what it prints through a sys.stdout bound at import time
    t0 = time.perf_counter()
    try:
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            code = run(args)
    except NotImplementedError as exc:
        return None, f"not built yet ({exc})"
    except Exception as exc:
        return None, f"failed: {type(exc).__name__}: {exc}"
    finally:
        t = time.perf_counter() - t0
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
    if code not in (0, 1, None):
        return None, f"exit {code}: {sink.getvalue().strip()[-300:]}"
    return t, ""


# ----------------------------------------------------------------------------------------------- main
def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None, help="recorder CPU window, s (default 20; quick 8)")
    ap.add_argument("--warmup", type=float, default=None, help="warm-up before the window, s (default 5; quick 3)")
    ap.add_argument("--replay-seconds", type=float, default=None,
                    help="length of the replayed recording, s (default 10; quick 3; at most 10: HDLC ends)")
    ap.add_argument("--quick", action="store_true", help="shorter windows (about 40 s in all)")
    ap.add_argument("--skip-stack", action="store_true", help="skip part 1 (no hil up / hil record)")
    args = ap.parse_args()
    duration = args.duration if args.duration is not None else (8.0 if args.quick else 20.0)
    warmup = args.warmup if args.warmup is not None else (3.0 if args.quick else 5.0)
    replay_s = args.replay_seconds if args.replay_seconds is not None else (3.0 if args.quick else 10.0)
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        tmp = Path(tmp)
        live = None
        if not args.skip_stack:
            live = bench_recorder_cpu(duration, warmup, tmp / "live")
        path = make_recording(tmp / "sim", replay_s)
        bench_replay_timing(path)
        bench_speed(path, tmp, live)
    return 0


if __name__ == "__main__":
    os.chdir(ROOT)
    raise SystemExit(main())
