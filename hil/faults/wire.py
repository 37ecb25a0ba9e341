"""`hil inject`'s bus faults: each wire fault (hil.faults.core.wirefaults) goes to the broker of a timed local bus
through its control socket (hil.busctl) when its window opens, and the broker's model carries it out on the wire.

`check()` comes before anything runs: the broker must answer, its bus must be timed (an instant bus, bit rate 0,
has no wire to fault), and every node a fault names must be on it; otherwise WireFaultError says why. `run()`
then sends each request at its time, counted from `t0_ns` (CLOCK_MONOTONIC, the broker's clock too), and keeps
what was sent and what the broker answered (a refusal at that time, e.g. a node that is bus-off already, is kept
as an error; nothing else is undone).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence

from hil import busctl
from hil.faults.core.wirefaults import WireFault


class WireFaultError(RuntimeError):
    """Bus faults that cannot be carried out here; the message says why."""


class WireInjector:
    """The wire faults of one local bus `channel`."""

    def __init__(self, channel: str, faults: Sequence[WireFault], *, now_ns: Callable[[], int] = time.monotonic_ns):
        self.channel = channel
        self.faults = sorted(faults, key=lambda f: f.window.start_ns)
        self.now_ns = now_ns
        self.log: list[dict] = []

    def check(self) -> dict:
        """The broker's info, once the bus is timed and every named node is on it (WireFaultError otherwise)."""
        try:
            info = busctl.info(self.channel)
            names = {row["name"] for row in busctl.nodes(self.channel)}
        except busctl.BusCtlError as exc:
            raise WireFaultError(f"bus faults need the broker of a timed local bus: {exc}") from exc
        if not info.get("bitrate_bps"):
            raise WireFaultError(f"the local bus {self.channel!r} is instant (bit rate 0): it has no wire to fault; "
                                 "start its broker with --bitrate N (e.g. 500000)")
        for fault in self.faults:
            missing = sorted(fault.nodes() - names)
            if missing:
                raise WireFaultError(f"no node {', '.join(map(repr, missing))} on the bus {self.channel!r}; its "
                                     f"nodes: {', '.join(sorted(names)) or 'none'}")
        return info

    def send(self, fault: WireFault) -> dict:
        """One fault's request, now; its log entry (the broker's answer, or its refusal under "error")."""
        request = fault.request()
        entry = {"t_ns": self.now_ns(), "fault": fault.kind, "request": request}
        try:
            entry["answer"] = busctl.fault(self.channel, **request)
        except busctl.BusCtlError as exc:
            entry["error"] = str(exc)
        self.log.append(entry)
        return entry

    def run(self, t0_ns: int, stop: threading.Event, on_sent: Callable[[dict], None] | None = None) -> list[dict]:
        """Each fault's request at t0_ns + its window's start (until `stop` is set); returns the log."""
        for fault in self.faults:
            while not stop.is_set():
                wait_ns = t0_ns + fault.window.start_ns - self.now_ns()
                if wait_ns <= 0:
                    break
                stop.wait(wait_ns / 1e9)
            if stop.is_set():
                break
            entry = self.send(fault)
            if on_sent is not None:
                on_sent(entry)
        return self.log
