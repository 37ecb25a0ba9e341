"""What a bench runs: its settings, the runs side by side (per bus: unloaded, each load, all loads), and the
command lines of its processes."""

from __future__ import annotations

import os
import shutil
import sys
from dataclasses import dataclass, fields
from pathlib import Path

INTERVAL_US = 10_000
BITRATE_BPS = 500_000                      # the bench's buses, as `hil up`'s in real time (hil.bus)
FLOOD_IDS = tuple(range(0x700, 0x7E0))     # 0x700-0x7DF: lower priority than every contract ID; not XCP's
# --load babble: the broker's babble fault, duty-cycled: every BABBLE_PERIOD_MS a babbler above every contract ID
# in priority holds the bus for BABBLE_HIGH_MS and one below them takes every idle slot for BABBLE_LOW_MS.
BABBLE_HIGH_ID, BABBLE_LOW_ID = 0x0F0, 0x130
BABBLE_PERIOD_MS, BABBLE_HIGH_MS, BABBLE_LOW_MS = 7.0, 0.5, 1.0
CONTRACT_FRAMES = 11                       # 7 plant + 4 controller frames of 8 bytes per 10 ms cycle
DAQ_MAX_SIGNALS = 16                       # --load daq tries this many signals first, then one fewer until admitted
PING_OUT_IDS = (0x120, 0x121, 0x122, 0x123, 0x124, 0x125, 0x12F)   # the plant's IDs, PLANT_STATUS last
PING_BACK_IDS = (0x100, 0x101, 0x108, 0x109)                        # the controller's, CTRL_STATUS last
PING_WARMUP = 20
STACK_READY = "Ctrl-C stops"
TAIL_MARGIN_S = 0.5                       # the stack runs on this long after the window
FIFO_PRIORITY = 10                        # hil.timing.DEFAULT_FIFO_PRIORITY, and cyclictest -p
# The machine's stalls: cyclictest every 1 ms on every CPU (pinned), above the services and the bus, so it sees
# each stall of a vCPU that the 10 ms reference, waking at one phase of one CPU, mostly sleeps through (a VM here
# holds one vCPU 7-8 ms about every 6 s, idle). The loop's late cycles are bounded by these, not by the reference's.
STALL_SAMPLER_US = 1_000
STALL_SAMPLER_PRIORITY = 12               # hil.timing.BUS_FIFO_PRIORITY + 1


class BenchError(RuntimeError):
    """The bench could not run (exit 3)."""


@dataclass(frozen=True)
class Settings:
    """One bench: the options of `hil bench jitter|latency` (times in s)."""

    view: str = "latency"                 # jitter | latency: which table is printed
    duration: float = 60.0                # measured window per run
    warmup: float = 3.0
    bus: tuple[str, ...] = ("auto",)
    load: tuple[str, ...] = ()            # cpu, bus, daq, babble, browser
    bus_load_pct: float = 50.0
    bitrate: int = BITRATE_BPS            # every local bus the bench starts (0: the instant bus)
    reference: str = "auto"               # auto | cyclictest | python
    pings: int = 200
    out: str | None = None
    check: bool = False
    channel: str | None = None            # local bus: the private channels' prefix
    hub_port: int | None = None
    strategy: str = "proposed"
    no_rt: bool = False
    argv: tuple[str, ...] | None = None   # the `hil` command line, re-run in a private network namespace

    @classmethod
    def from_args(cls, args) -> Settings:
        """From the parsed options (attributes of the same names)."""
        values = {f.name: getattr(args, f.name, f.default) for f in fields(cls)}
        for name in ("bus", "load", "argv"):
            if values[name] is not None:
                values[name] = tuple(values[name])
        return cls(**values)

    @property
    def channel_prefix(self) -> str:
        return self.channel or f"bench-{os.getpid()}"


@dataclass(frozen=True)
class RunSpec:
    bus: str                  # resolved backend
    requested: str
    loads: tuple[str, ...]

    @property
    def label(self) -> str:
        return "+".join((self.bus, *self.loads))


def plan_runs(buses, loads, resolve) -> list[RunSpec]:
    """Per bus: the unloaded run, then each load alone, then all loads together (when more than one)."""
    loads = list(loads)
    sets: list[tuple[str, ...]] = [()]
    sets += [(x,) for x in loads]
    if len(loads) > 1:
        sets.append(tuple(loads))
    runs, seen = [], set()
    for requested in buses:
        backend = resolve(requested)
        for s in sets:
            spec = RunSpec(backend, requested, s)
            if spec.label not in seen:
                seen.add(spec.label)
                runs.append(spec)
    return runs


def worker_argv(role: str, *extra: str) -> list[str]:
    """One of the bench's helper processes (rig.bench.workers)."""
    return [sys.executable, "-m", "rig.bench.workers", role, *extra]


def bus_options(backend: str, channel: str, hub_port: int, bitrate_bps: int) -> list[str]:
    """The bus options of the stack and the workers; the bit rate is the local bus's (a kernel interface has its
    own, the hub none)."""
    rate = ["--bitrate", str(bitrate_bps)] if backend == "local" else []
    return ["--bus", backend, "--channel", channel, "--hub-port", str(hub_port), *rate]


def timed(backend: str, bitrate_bps: int) -> bool:
    """A bus with wire time: the local bus above 0 bit/s (vcan, the hub and the instant local bus have none)."""
    return backend == "local" and bitrate_bps > 0


def min_bitrate_bps(frame_bits: int) -> int:
    """The lowest bit rate whose 10 ms cycle holds the contract's frames at `frame_bits` each."""
    return -(-CONTRACT_FRAMES * frame_bits * 1_000_000 // INTERVAL_US)


def reference_argv(kind: str, n: int, json_path: Path, out_path: Path, no_rt: bool) -> list[str]:
    """cyclictest (histogram and per-sample output) or the Python reference loop, `n` samples of 10 ms."""
    if kind == "cyclictest":
        rt = [] if no_rt else ["-p", str(FIFO_PRIORITY), "-m"]
        return [shutil.which("cyclictest") or "cyclictest", "-i", str(INTERVAL_US), *rt, "-t", "1", "-l", str(n),
                "-h", "20000", "-v", f"--json={json_path}"]
    return worker_argv("pyref", "--n", str(n), "--interval-us", str(INTERVAL_US), "--out", str(out_path),
                       *(["--no-rt"] if no_rt else []))


def stall_sampler_argv(seconds: float, json_path: Path, no_rt: bool) -> list[str]:
    """cyclictest as the machine's stall sampler: one thread per CPU, pinned, every STALL_SAMPLER_US."""
    rt = [] if no_rt else ["-p", str(STALL_SAMPLER_PRIORITY), "-m"]
    n = max(1, round(seconds * 1e6 / STALL_SAMPLER_US))
    return [shutil.which("cyclictest") or "cyclictest", "-i", str(STALL_SAMPLER_US), *rt,
            "-t", str(os.cpu_count() or 1), "-a", "-l", str(n), "-h", "20000", "-q", f"--json={json_path}"]


def run_seconds(settings: Settings) -> float:
    """The timed part of one run: warm-up, window and both ping bursts."""
    return settings.warmup + settings.duration + 2 * (settings.pings + PING_WARMUP) * INTERVAL_US / 1e6
