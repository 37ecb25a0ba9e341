"""controller_svc: the controller service.

Built from a bus, a clock and a `ControllerNode`. It reacts to each cycle's sensor frames: when the plant's
PLANT_STATUS closes a cycle, the node steps the controller and the service sends the four answer frames at
once. In real time it also keeps a deadline timer: when no cycle arrives within `deadline_ms` of the last
one (a dead or muted plant), it runs a cycle on held inputs flagged INPUT_TIMEOUT and keeps answering every
10 ms, so the plant and the bus see the controller bridge two cycles and flag DEGRADED on the third. A wake-up
that finds several periods gone (this process was stalled) runs one deadline cycle, not one per period. In
lockstep the plant owns time and the timer is off.

With an XCP endpoint (`controller_svc.xcp.endpoint`, on by default in `hil controller run`) the frames with the XCP
command ID go to it instead of the node; they are answered one at a time only while no other frame waits, and DAQ
is sampled after each cycle's frames are sent.

`lock` is held while a cycle is stepped, answered and logged, so another thread (the batch orders of
`hil controller run --batch`) can swap in a fresh `node` between runs without splitting a cycle.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import can

from controller_svc.node import ControllerNode
from hil.bus import send_burst
from hil.clock import Clock, MonotonicClock
from hil.timing import IdleCollector, TimingLog

CYCLE_NS = 10_000_000


@dataclass
class ControllerRunStats:
    cycles: int = 0
    deadline_cycles: int = 0
    deadline_periods_skipped: int = 0  # periods this process slept through itself (no catch-up answers)
    frames_sent: int = 0
    frames_received: int = 0
    enobufs: int = 0          # frames the bus's transmit queue refused (ENOBUFS), not sent
    error_frames: int = 0     # bus error reports received (never decoded)


class ControllerService:
    def __init__(self, bus: can.BusABC, node: ControllerNode, *, clock: Clock | None = None, lockstep: bool = False,
                 deadline_ms: float = 15.0, on_cycle: Callable[[ControllerNode], None] | None = None,
                 timing: TimingLog | None = None, collector: IdleCollector | None = None, xcp=None):
        self.bus = bus
        self.node = node
        self.clock = clock or MonotonicClock()
        self.lockstep = lockstep
        self.deadline_ns = int(deadline_ms * 1e6)
        self.on_cycle = on_cycle
        self.stats = ControllerRunStats()
        self.lock = threading.Lock()
        self.timing = timing            # stage timestamps per answered cycle (hil.timing)
        self.collector = collector      # garbage collection between cycles, where there is slack
        self.xcp = xcp                  # XCP slave (controller_svc.xcp.endpoint.XcpEndpoint), answered between cycles

    def _send(self, frames, rx_ns: int = -1, start_ns: int = -1, deadline: bool = False) -> None:
        end_ns = self.clock.now_ns()
        refused = send_burst(self.bus, [can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)
                                        for frame_id, data in frames])
        if self.timing is not None:
            rec = self.node.last
            self.timing.add((rec.cycle, rx_ns, start_ns, end_ns, self.clock.now_ns(), int(deadline),
                             int(rec.telemetry.mode), int(rec.flags)))
        self.stats.frames_sent += len(frames) - refused
        self.stats.enobufs += refused
        self.stats.cycles += 1
        if self.xcp is not None:  # XCP: DAQ sampled at the cycle's end, after its frames are out
            self._send_xcp(self.xcp.after_cycle(self.node))
        if self.on_cycle is not None:
            self.on_cycle(self.node)

    def _send_xcp(self, frames) -> None:
        if frames:
            refused = send_burst(self.bus, [can.Message(arbitration_id=i, data=d, is_extended_id=False)
                                            for i, d in frames])
            self.stats.frames_sent += len(frames) - refused
            self.stats.enobufs += refused

    def run(self, *, stop: threading.Event | None = None, idle_timeout_s: float | None = None,
            max_cycles: int | None = None) -> ControllerRunStats:
        clock = self.clock
        next_deadline: int | None = None
        last_rx = clock.now_ns()
        while not (stop is not None and stop.is_set()):
            if max_cycles is not None and self.stats.cycles >= max_cycles:
                break
            now = clock.now_ns()
            if idle_timeout_s is not None and now - last_rx > idle_timeout_s * 1e9:
                break
            timeout = 0.1
            if not self.lockstep and next_deadline is not None:
                timeout = min(timeout, max(next_deadline - now, 0) / 1e9)
                if self.collector is not None:  # the cycle's answer is out: collect in the wait, if it is long
                    self.collector.maybe(next_deadline - now - 6_000_000)
            xcp = self.xcp
            msg = self.bus.recv(0.0 if xcp is not None and xcp.pending else timeout)
            now = clock.now_ns()
            if msg is not None and msg.is_error_frame:   # a bus error report: its ID holds error classes
                self.stats.error_frames += 1
                msg = None   # as no frame: a due deadline cycle still runs
            if msg is not None and xcp is not None and xcp.accepts(msg.arbitration_id, msg.is_extended_id):
                last_rx = now       # XCP: queued, answered below once no other frame waits
                self.stats.frames_received += 1
                xcp.enqueue(msg.data)
                continue
            if msg is None and xcp is not None and xcp.pending and (
                    self.lockstep or next_deadline is None or now < next_deadline):  # a due deadline cycle first
                with self.lock:
                    self._send_xcp(xcp.answer_next(self.node))
                continue
            if msg is not None:
                last_rx = now
                self.stats.frames_received += 1
                with self.lock:
                    start = clock.now_ns()
                    frames = self.node.on_frame(msg.arbitration_id, bytes(msg.data), now)
                    if frames:
                        self._send(frames, now, start)
                        next_deadline = now + self.deadline_ns
            elif not self.lockstep and next_deadline is not None and now >= next_deadline:
                with self.lock:
                    self._send(self.node.on_deadline(now), -1, now, deadline=True)
                self.stats.deadline_cycles += 1
                # Periods this process slept through itself (a stall of the machine, which stalls the plant too)
                # get no catch-up cycles: a burst of them on waking counted the same silence up to five times,
                # drove the controller DEGRADED a millisecond before the plant's queued frames arrived, and
                # answered nobody.
                missed = (now - next_deadline) // CYCLE_NS
                self.stats.deadline_periods_skipped += missed
                next_deadline += (missed + 1) * CYCLE_NS
        return self.stats
