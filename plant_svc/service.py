"""plant_svc: the plant emulator service, the time master of the loop.

Built from a bus, a clock and a `PlantNode` (docs/design.md §11, rule 3). Two clocks:

- **real time**: sensor frames leave at every absolute 10 ms deadline; controller frames are received
  while waiting and tagged with the first physics step that starts after their receipt; at the next
  deadline the interval's ten 1 ms physics steps are computed (so commands apply at the next physics step
  after receipt, as on a real-time PC, without spinning a 1 kHz loop on a shared laptop core);
- **lockstep**: virtual time. After sending cycle k the plant waits for the controller's answer to k
  (CTRL_STATUS echoing k), applies it from the interval's first step, and only then computes cycle k+1.
  It runs as fast as the CPU allows and is deterministic. The answer to the final frames is awaited as well,
  so a plant that runs several manoeuvres on one bus (`hil plant run --batch`) starts each with a quiet bus.

A run ends when the manoeuvre finishes (course completed or time budget spent), after `max_cycles`, or
when `stop` is set; the last frames carry PlantMode FINISHED.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from hil.bus import send_burst
from hil.clock import Clock, MonotonicClock, RateKeeper
from hil.core.types import PlantMode
from hil.timing import IdleCollector, TimingLog
from plant_svc.node import PlantNode

CYCLE_NS = 10_000_000
LATE_FLAG_NS = 1_000_000  # PLANT_STATUS.PlantFlags bit 6: the cycle started this much after its deadline


@dataclass
class PlantRunStats:
    cycles: int = 0
    frames_sent: int = 0
    frames_received: int = 0
    answered_cycles: int = 0
    lockstep_timeouts: int = 0
    late_cycles: int = 0
    skipped_periods: int = 0
    max_lateness_us: int = 0
    muted_cycles: int = 0
    errors: list[str] = field(default_factory=list)
    enobufs: int = 0          # sensor frames the bus's transmit queue refused (ENOBUFS), not sent
    error_frames: int = 0     # bus error reports received (never decoded)


class PlantService:
    def __init__(self, bus: can.BusABC, node: PlantNode, *, clock: Clock | None = None, lockstep: bool = False,
                 reply_timeout_s: float = 1.0, on_cycle: Callable[[PlantNode], None] | None = None,
                 mute: Callable[[int], bool] | None = None, timing: TimingLog | None = None,
                 collector: IdleCollector | None = None):
        self.bus = bus
        self.node = node
        self.clock = clock or MonotonicClock()
        self.lockstep = lockstep
        self.reply_timeout_ns = int(reply_timeout_s * 1e9)
        self.on_cycle = on_cycle
        self.mute = mute or (lambda cycle: False)
        self.stats = PlantRunStats()
        self._step_ns = round(node.plant.params.dt_s * 1e9)
        self.round_trips_ns: list[int] = []  # sensor frames out -> the controller's CTRL_STATUS back (serve)
        self.lateness_ns: list[int] = []     # how late each real-time cycle woke (serve; the telemetry drains it)
        self._sent_ns = 0
        self._rtt_cycle: int | None = None
        self.timing = timing            # stage timestamps per real-time cycle (hil.timing)
        self.collector = collector      # garbage collection in the interval's slack
        self._cmd_rx: tuple[int, int] = (-1, -1)
        self._wake_ns = 0
        self.rate: RateKeeper | None = None

    def _send(self, frames) -> None:
        if self.mute(self.node.cycle):
            self.stats.muted_cycles += 1
            return
        refused = send_burst(self.bus, [can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
                                        for frame_id, data in frames])
        self.stats.frames_sent += len(frames) - refused
        self.stats.enobufs += refused

    def _receive(self, timeout_s: float, interval_start_ns: int | None) -> bool:
        """Feed one received frame (if any) to the node; returns whether one came."""
        msg = self.bus.recv(max(timeout_s, 0.0))
        if msg is None:
            return False
        if msg.is_error_frame:   # a bus error report: its ID holds error classes (0x100 is also a contract ID)
            self.stats.error_frames += 1
            return True
        self.stats.frames_received += 1
        if interval_start_ns is None:
            step = 0
        else:
            step = max(0, math.ceil((self.clock.now_ns() - interval_start_ns) / self._step_ns))
        self.node.on_frame(msg.arbitration_id, bytes(msg.data), step)
        if self._rtt_cycle is not None and self.node.last_echo == self._rtt_cycle % 65536:
            now = self.clock.now_ns()
            self.round_trips_ns.append(now - self._sent_ns)
            self._cmd_rx = (now, step)
            self._rtt_cycle = None
        return True

    def _interval(self, rate: RateKeeper, cycle: int, deadline_ns: int, wake_ns: int) -> None:
        """Receive the controller's answer until the next deadline; collect garbage in the slack once answered."""
        interval_start = self.clock.now_ns()
        while (remaining := rate.time_to_deadline_ns()) > RateKeeper.SPIN_NS:
            if self.collector is not None and self._rtt_cycle is None:
                self.collector.maybe(remaining)
                remaining = rate.time_to_deadline_ns()
                if remaining <= RateKeeper.SPIN_NS:
                    break
            self._receive((remaining - RateKeeper.SPIN_NS) / 1e9, interval_start)
        lateness = rate.keep_time()
        self.node.cycle_late = lateness > LATE_FLAG_NS
        if len(self.lateness_ns) < 100_000:
            self.lateness_ns.append(lateness)
        if self.timing is not None:
            self.timing.add((cycle, deadline_ns, wake_ns, self._sent_ns, *self._cmd_rx))
        self._wake_ns = self.clock.now_ns()  # the next cycle's wake-up (its physics and send follow)

    def serve(self, *, stop: threading.Event, before_cycle: Callable[[], None] | None = None) -> PlantRunStats:
        """Real time until `stop`: a parked plant (IDLE, FINISHED) keeps the 10 ms cycle and the bus alive;
        `before_cycle` runs at each cycle boundary on this thread (run control applies there)."""
        node = self.node
        rate = self.rate = RateKeeper(CYCLE_NS, self.clock)
        while not stop.is_set():
            deadline_ns, wake_ns = rate.next_deadline_ns - rate.period_ns, self._wake_ns or self.clock.now_ns()
            if before_cycle is not None:
                before_cycle()
            self._send(node.sensor_frames())
            cycle = node.cycle
            self._sent_ns, self._rtt_cycle, self._cmd_rx = self.clock.now_ns(), cycle, (-1, -1)
            if self.on_cycle is not None:
                self.on_cycle(node)
            self._interval(rate, cycle, deadline_ns, wake_ns)
            if node.last_echo == cycle % 65536:
                self.stats.answered_cycles += 1
            if node.mode is PlantMode.RUNNING:
                node.advance()
            else:
                node.idle()
            self.stats.cycles += 1
        self.stats.late_cycles = rate.stats.late
        self.stats.skipped_periods = rate.stats.skipped
        self.stats.max_lateness_us = rate.stats.max_lateness_ns // 1000
        return self.stats

    def run(self, *, max_cycles: int | None = None, stop: threading.Event | None = None) -> PlantRunStats:
        node = self.node
        rate = self.rate = RateKeeper(CYCLE_NS, self.clock)
        while True:
            deadline_ns, wake_ns = rate.next_deadline_ns - rate.period_ns, self._wake_ns or self.clock.now_ns()
            self._send(node.sensor_frames())
            cycle = node.cycle
            self._sent_ns, self._cmd_rx = self.clock.now_ns(), (-1, -1)
            if not self.lockstep:
                self._rtt_cycle = cycle
            if self.on_cycle is not None:
                self.on_cycle(node)
            last = node.finished or (max_cycles is not None and self.stats.cycles >= max_cycles) or (
                stop is not None and stop.is_set())
            if self.lockstep:
                # The answer to the last frames is awaited too, so none is left on the bus for the next run.
                deadline = self.clock.now_ns() + self.reply_timeout_ns
                while node.last_echo != cycle % 65536 and self.clock.now_ns() < deadline:
                    self._receive(0.05, None)
                if node.last_echo == cycle % 65536:
                    self.stats.answered_cycles += not last
                elif not last:
                    self.stats.lockstep_timeouts += 1
            if last:
                break
            if not self.lockstep:
                self._interval(rate, cycle, deadline_ns, wake_ns)
                if node.last_echo == cycle % 65536:
                    self.stats.answered_cycles += 1
            node.advance()
            self.stats.cycles += 1
        self.stats.late_cycles = rate.stats.late
        self.stats.skipped_periods = rate.stats.skipped
        self.stats.max_lateness_us = rate.stats.max_lateness_ns // 1000
        return self.stats
