"""`hil bench jitter` and `hil bench latency`: the timing suites, one runner with two views of the same runs.

Each run starts the real stack (`hil up --no-dashboard`: bus, controller, plant, repeating HDLC, the services
SCHED_FIFO with mlockall and the gc frozen) on a private bus and private Zenoh ports, skips a warm-up, and then
measures for `--duration` seconds, in that same window, the reference: cyclictest at a 10 ms interval
(`-i 10000 -p 10 -m -t 1`, histogram and per-sample output) or, where cyclictest is missing, a minimal Python
loop (absolute 10 ms deadlines, sleep, wake-up lateness; SCHED_FIFO 10 and mlockall as well). When the window
closes the stack stops, the services write their per-cycle stage timestamps (hil.timing), and a pair of tiny
processes pings over a private bus of the same backend (200 pings, one every 10 ms: one frame each way, and
the stack's 7 frames out and 4 back), so the stack's own overhead shows beside its end-to-end latency.

`--load cpu` adds one CPU hog per core, `--load bus` a flood of 8-byte frames on 0x700-0x7DF (below every
contract ID and XCP's 0x7E0/0x7E1 in priority) at `--bus-load-pct` of the bit rate from a separate process on
the stack's bus (and on the ping's), `--load daq` a pyxcp master running the largest DAQ list the controller's
bus budget (60 %) admits, `--load babble` the timed broker's babble fault, duty-cycled, above and below the
contract's IDs; with `--load` the runner measures the unloaded run and each loaded one, side by side. `--bus
local,hub` runs each backend in turn. On the local bus every bus the bench starts runs at `--bitrate` (500000:
a bit-timed CAN bus, as `hil up` in real time; 0: the instant bus), and the broker's frame trace gives each
cycle's wire time beside the model, each contract frame's wait for the bus and, under load, its extra delay
against the bound (rig.bench.wire). vcan and the hub have no wire time, and their figures hold for a bus
without one. The analysis is hil.latency and rig.bench.wire (definitions there and in the README's "Timing" and
"Bus timing"). Output in `--out`: bench.json (everything), summary.txt (the screen printed), lateness_<run>.png
and latency_<run>.png, and per run the raw timing files, the broker's trace and the reference's output.

Exit status: 0 done (and with --check every threshold held), 1 a --check threshold failed (each is printed),
2 bad arguments, 3 the bench could not run (the stack or the reference did not start).
"""

from __future__ import annotations

import argparse

from hil import argtypes
from rig.bench.plan import BABBLE_HIGH_ID, BABBLE_HIGH_MS, BABBLE_LOW_ID, BABBLE_LOW_MS, BABBLE_PERIOD_MS, BITRATE_BPS

BUSES = ("auto", "socketcan", "hub", "local")
LOADS = ("cpu", "bus", "daq", "babble", "browser")

_duration = argtypes.number(float, lo=0, hi=86_400, lo_open=True, unit="s", what="a number of seconds")
_warmup = argtypes.number(float, lo=0, hi=600, unit="s", what="a number of seconds")
_pct = argtypes.number(float, lo=0, hi=100, lo_open=True, unit="%", what="a percentage")
_pings = argtypes.number(int, lo=10, hi=100_000)
_port = argtypes.number(int, lo=1024, hi=65535, what="a port number")
_bus_list = argtypes.choice_list(BUSES, what="bus", refused={
    "virtual": "the virtual bus is in-process only; the stack needs local, hub or socketcan"})
_load_list = argtypes.choice_list(LOADS, what="load")

VIEWS = {
    "jitter": ("cycle jitter of the plant and the controller against cyclictest",
               "Run the real stack and, in the same window, cyclictest (or a Python reference loop); print the "
               "plant's wake-up lateness and period error, the controller's answer period, compute time and cycle "
               "kinds, and the ratios to the reference. Writes the full report (bench.json) as `hil bench "
               "latency` does."),
    "latency": ("end-to-end latency sensor TX -> command RX, broken down, against the bare transport",
                "Run the real stack and, in the same window, cyclictest (or a Python reference loop); print the "
                "end-to-end latency from the plant's sensor TX to its receipt of the controller's answer, broken "
                "down into transport out, queue/decode, compute, encode/send and transport back, beside the bare "
                "transport round trip on the same backend, the bus load and what a real 500 kbit/s bus would add. "
                "Writes the full report (bench.json) as `hil bench jitter` does."),
}


def add_parsers(sub) -> None:
    """`hil bench jitter` and `hil bench latency` under `sub` (the `bench` subparsers)."""
    from hil import latency as L  # why: start-up time (numpy), only once the bench's parser is built

    epilog = (f"--check thresholds (hil.latency): mean plant period within {L.MEAN_PERIOD_TOLERANCE:.0%} of 10 ms; "
              f"period std/period <= {L.STD_OVER_PERIOD_MAX:g}; end-to-end p99 <= {L.E2E_P99_MAX_NS / 1e6:g} ms "
              "(on the timed bus plus the contract's worst-case wire time, 2.97 ms at 500 kbit/s); "
              "degraded controller cycles, and late or unanswered plant cycles, each <= the reference's stalls "
              "(samples > 5 ms late) in the same run; our p99 "
              f"wake-up lateness <= max({L.LATENESS_RATIO_MAX:g} x the reference's p99, "
              f"{L.LATENESS_FLOOR_NS / 1e6:g} ms); on the timed local bus, every cycle's wire time within 2 % of "
              "the model. Exit 0 done, 1 a threshold failed (--check), 2 bad arguments, 3 the bench could not run.")
    for name, (help_text, description) in VIEWS.items():
        p = sub.add_parser(name, help=help_text, description=" ".join([description, *__doc__.split("\n\n")[1:3]]),
                           epilog=epilog)
        add_arguments(p)
        p.set_defaults(func=run, view=name)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=_duration, default=60.0, metavar="S",
                   help="measured window per run in seconds, after the warm-up (default 60)")
    p.add_argument("--warmup", type=_warmup, default=3.0, metavar="S",
                   help="seconds of the running stack skipped before the window (default 3)")
    p.add_argument("--bus", type=_bus_list, default=["auto"], metavar="LIST",
                   help="bus backend(s), comma-separated, each run in turn: auto (what `hil up` picks: socketcan "
                        "if vcan0 exists, which has no wire time, else the local bus), socketcan, hub, local (the "
                        "bit-timed bus at --bitrate) (default auto)")
    p.add_argument("--load", type=_load_list, default=[], metavar="LIST",
                   help="also run under load: cpu (one busy process per core), bus (a frame flood on 0x700-0x7DF "
                        "from a separate process), daq (a pyxcp DAQ list at the controller's 60 %% bus budget), "
                        f"babble (timed local bus: every {BABBLE_PERIOD_MS:g} ms a babbler on 0x{BABBLE_HIGH_ID:03X} "
                        f"for {BABBLE_HIGH_MS:g} ms and one on 0x{BABBLE_LOW_ID:03X} for {BABBLE_LOW_MS:g} ms), "
                        "browser (the dashboard with headless Debian Chromium viewing it; the whole bench then runs "
                        "in a private network namespace), or a list such as cpu,bus (each alone and all together); "
                        "the unloaded run comes first")
    p.add_argument("--bus-load-pct", type=_pct, default=50.0, metavar="P",
                   help="--load bus: the flood's worst-case load in %% of the bit rate (default 50)")
    p.add_argument("--bitrate", type=argtypes.bitrate, default=BITRATE_BPS, metavar="BPS",
                   help=f"local bus: the bit rate of every bus the bench starts, the stack's and the ping pair's, "
                        f"{argtypes.bitrate.span} and at least what the contract's 11 frames need in a 10 ms cycle; "
                        f"0: the instant bus, without wire time (default {BITRATE_BPS}, as `hil up` in real time)")
    p.add_argument("--reference", choices=["auto", "cyclictest", "python"], default="auto",
                   help="the reference loop: cyclictest (rt-tests), the Python loop, or auto: cyclictest where "
                        "installed (default auto)")
    p.add_argument("--pings", type=_pings, default=200, metavar="N",
                   help="bare transport round trips per burst shape, one per 10 ms (default 200)")
    p.add_argument("--out", metavar="DIR", type=argtypes.output_dir,
                   help="output directory (default out/bench/<timestamp>)")
    p.add_argument("--check", action="store_true", help="exit 1 when a threshold fails (see below), printing which")
    p.add_argument("--channel", metavar="NAME",
                   help="local bus: channel name prefix of the private buses (default bench-<pid>)")
    p.add_argument("--hub-port", type=_port, metavar="P",
                   help="hub: the stack's private hub port, which must be free (default: a free port)")
    p.add_argument("--strategy", default="proposed", choices=["proposed", "dyn", "mpc", "passive"],
                   help="control strategy of the stack (default proposed)")
    p.add_argument("--no-rt", action="store_true",
                   help="services, ping pair and reference without SCHED_FIFO and mlockall (plain scheduler)")


def run(args) -> int:
    from rig.bench.plan import Settings  # why: start-up time (the runner and its analysis load on use)
    from rig.bench.run import run as run_bench  # why: as above

    return run_bench(Settings.from_args(args))
