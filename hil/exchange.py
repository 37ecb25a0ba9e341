"""Contract exchange: one process speaks as the plant, another as the controller, over a real bus.

This is the transport's acceptance check and the first main job: the plant side sends its seven frames
every 10 ms (PLANT_STATUS last, carrying the cycle counter); the controller side checks that the whole
cycle arrived, in order, E2E-valid and with exactly the values sent, then answers with its four frames
(CTRL_STATUS last, echoing the cycle). The plant side checks the answers the same way and measures the
round trip. Signal values follow a deterministic low-discrepancy sequence over each signal's full raw
range, so every bit of every signal is exercised and both sides can compute what they should receive.

Each side prints a JSON summary as its last line of output; the controller side first prints READY once
it is on the bus, so a supervisor can start the plant only when nothing will be missed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from dataclasses import asdict, dataclass, field

import can

from hil import argtypes
from hil.bus import BusError, add_bus_arguments, bus_config_from_args, open_bus
from hil.clock import MonotonicClock, RateKeeper
from hil.contract import load_codec
from hil.core.codec import Codec, MessageSpec, RxMonitor, RxStatus, SignalSpec

CYCLE_NS = 10_000_000
_PHI = 0.6180339887498949
_PSI = 0.7548776662466927
_CYCLE_SIGNALS = {("PLANT_STATUS", "CycleCounter"), ("CTRL_STATUS", "CycleEcho")}


def pattern_value(sig: SignalSpec, k: int, salt: int) -> float:
    frac = ((k + 1) * _PHI + salt * _PSI) % 1.0
    raw = sig.raw_min + round(frac * (sig.raw_max - sig.raw_min))
    return raw * sig.scale + sig.offset


def cycle_values(spec: MessageSpec, k: int) -> dict[str, float]:
    values = {}
    for i, sig in enumerate(spec.signals):
        if (spec.name, sig.name) in _CYCLE_SIGNALS:
            values[sig.name] = float(k % 65536)
        else:
            values[sig.name] = pattern_value(sig, k, spec.frame_id * 31 + i)
    return values


@dataclass
class SideReport:
    role: str
    backend: str = ""
    cycles_sent: int = 0
    cycles_checked: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    incomplete_cycles: int = 0
    misordered: int = 0
    value_mismatches: int = 0
    e2e_errors: dict[str, int] = field(default_factory=dict)
    all_valid: bool = False
    rtt_p50_ms: float | None = None
    rtt_p99_ms: float | None = None
    rtt_max_ms: float | None = None
    lateness: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return (not self.errors and self.incomplete_cycles == 0 and self.misordered == 0
                and self.value_mismatches == 0 and not any(self.e2e_errors.values()) and self.all_valid)


class CycleChecker:
    """Checks that each cycle of the peer's frames arrives whole, in order, valid and with the right values."""

    def __init__(self, codec: Codec, peer: str, cycle_signal: tuple[str, str], report: SideReport):
        self.order = [s.name for s in codec.sent_by(peer)]
        self.specs = {s.name: s for s in codec.sent_by(peer)}
        self.last_name, self.cycle_field = cycle_signal
        if self.order[-1] != self.last_name:
            raise ValueError(f"{peer} must send {self.last_name} last (CAN-ID order)")
        self.monitor = RxMonitor(codec, self.order)
        self.report = report
        self.pending: list[tuple[str, dict]] = []
        self.expected_cycle = 0

    def feed(self, msg: can.Message, t_ns: int) -> int | None:
        """Returns the cycle number when a whole cycle has been checked."""
        if msg.is_error_frame:   # a bus error report (its ID holds error classes), no frame of the contract
            return None
        result = self.monitor.feed(msg.arbitration_id, msg.data, t_ns)
        if result.status is RxStatus.UNKNOWN_ID:
            return None
        self.report.frames_received += 1
        if result.status is not RxStatus.OK:
            return None
        self.pending.append((result.name, result.values))
        if result.name != self.last_name:
            return None
        k = int(result.values[self.cycle_field])
        names = [n for n, _ in self.pending]
        if names != self.order:
            if sorted(names) == sorted(self.order):
                self.report.misordered += 1
            else:
                self.report.incomplete_cycles += 1
        gap = (k - self.expected_cycle) % 65536
        if gap and gap < 32768:
            self.report.incomplete_cycles += gap  # whole cycles that never arrived
        elif gap:
            self.report.misordered += 1  # a cycle older than one already seen
        for name, values in self.pending:
            if values != cycle_values(self.specs[name], k):
                self.report.value_mismatches += 1
        self.pending.clear()
        self.expected_cycle += gap + 1 if gap < 32768 else 1
        self.report.cycles_checked += 1
        return k

    def finish(self) -> None:
        self.report.e2e_errors = {k: v for k, v in self.monitor.error_totals().items() if k != "unknown_id"}
        self.report.all_valid = self.monitor.all_valid()


def _send_cycle(bus: can.BusABC, codec: Codec, specs: list[MessageSpec], k: int) -> int:
    for spec in specs:
        frame_id, data = codec.encode(spec.name, cycle_values(spec, k))
        bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
    return len(specs)


def run_plant(bus: can.BusABC, codec: Codec, *, cycles: int, lockstep: bool = False,
              reply_timeout_s: float = 2.0, progress=None) -> SideReport:
    clock = MonotonicClock()
    report = SideReport(role="plant")
    checker = CycleChecker(codec, "CONTROLLER", ("CTRL_STATUS", "CycleEcho"), report)
    own = codec.sent_by("PLANT")
    sent_ns: dict[int, int] = {}
    rtts: list[int] = []
    answered = -1

    def drain(timeout_s: float) -> None:
        nonlocal answered
        msg = bus.recv(timeout_s)
        while msg is not None:
            now = clock.now_ns()
            k = checker.feed(msg, now)
            if k is not None:
                answered = checker.expected_cycle - 1
                if answered in sent_ns:
                    rtts.append(now - sent_ns.pop(answered))
            msg = bus.recv(0)

    rate = RateKeeper(CYCLE_NS, clock)
    for k in range(cycles):
        if lockstep:
            deadline = clock.now_ns() + int(reply_timeout_s * 1e9)
            while answered < k - 1 and clock.now_ns() < deadline:
                drain(0.05)
            if answered < k - 1:
                report.errors.append(f"no answer to cycle {k - 1} within {reply_timeout_s} s")
                break
        else:
            # Receive while waiting, so a round trip is timed when the answer lands, not at the next tick.
            while (remaining := rate.time_to_deadline_ns()) > RateKeeper.SPIN_NS:
                drain((remaining - RateKeeper.SPIN_NS) / 1e9)
            rate.keep_time()
        sent_ns[k] = clock.now_ns()
        report.frames_sent += _send_cycle(bus, codec, own, k)
        report.cycles_sent += 1
        drain(0)
        if progress is not None:
            progress(k + 1)
    deadline = clock.now_ns() + int(reply_timeout_s * 1e9)
    while answered < report.cycles_sent - 1 and clock.now_ns() < deadline:
        drain(0.05)
    if report.cycles_checked < report.cycles_sent:
        report.incomplete_cycles += report.cycles_sent - report.cycles_checked
    checker.finish()
    if rtts:
        ms = sorted(r / 1e6 for r in rtts)
        report.rtt_p50_ms = round(statistics.median(ms), 4)
        report.rtt_p99_ms = round(ms[min(len(ms) - 1, int(0.99 * len(ms)))], 4)
        report.rtt_max_ms = round(ms[-1], 4)
    report.lateness = {"late_cycles": rate.stats.late, "skipped_periods": rate.stats.skipped,
                       "max_lateness_us": rate.stats.max_lateness_ns // 1000}
    return report


def run_controller(bus: can.BusABC, codec: Codec, *, cycles: int, idle_timeout_s: float = 5.0,
                   progress=None, ready=None) -> SideReport:
    clock = MonotonicClock()
    report = SideReport(role="controller")
    checker = CycleChecker(codec, "PLANT", ("PLANT_STATUS", "CycleCounter"), report)
    own = codec.sent_by("CONTROLLER")
    last_rx_ns = clock.now_ns()
    if ready is not None:
        ready()
    while report.cycles_checked < cycles:
        msg = bus.recv(0.1)
        now = clock.now_ns()
        if msg is None:
            if now - last_rx_ns > idle_timeout_s * 1e9:
                report.errors.append(f"no frame for {idle_timeout_s} s after {report.cycles_checked} cycles")
                break
            continue
        last_rx_ns = now
        k = checker.feed(msg, now)
        if k is not None:
            report.frames_sent += _send_cycle(bus, codec, own, k)
            report.cycles_sent += 1
            if progress is not None:
                progress(report.cycles_checked)
    checker.finish()
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--role", required=True, choices=["plant", "controller"], help="which side to speak as")
    parser.add_argument("--cycles", type=argtypes.count, default=1000, metavar="N",
                        help="cycles of 10 ms to exchange (default 1000)")
    parser.add_argument("--lockstep", action="store_true",
                        help="plant waits for each answer instead of pacing at 10 ms (for slow guests)")
    parser.add_argument("--idle-timeout", type=argtypes.seconds, default=10.0, metavar="S",
                        help="controller gives up after this many seconds without a frame (default 10)")
    parser.add_argument("--reply-timeout", type=argtypes.seconds, default=2.0, metavar="S",
                        help="plant: give up when an answer (lockstep) or the last answers take longer (default 2)")
    parser.add_argument("--json", metavar="PATH", type=argtypes.output_path, help="also write the summary to PATH")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.cycles <= 0:
        print("hil exchange: --cycles must be positive", file=sys.stderr)
        return 2
    codec = load_codec()
    try:
        handle = open_bus(bus_config_from_args(args, lockstep=args.lockstep, node_name=f"exchange-{args.role}"))
    except (BusError, ValueError) as exc:
        print(f"hil exchange: {exc}", file=sys.stderr)
        return 2
    with handle:
        if args.role == "plant":
            report = run_plant(handle.bus, codec, cycles=args.cycles, lockstep=args.lockstep,
                               reply_timeout_s=args.reply_timeout)
        else:
            report = run_controller(handle.bus, codec, cycles=args.cycles, idle_timeout_s=args.idle_timeout,
                                    ready=lambda: print("READY", flush=True))
        report.backend = handle.backend
    summary = asdict(report) | {"clean": report.clean}
    text = json.dumps(summary, sort_keys=True)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    print(text)
    return 0 if report.clean else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.exchange", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
