"""`hil bus monitor`: a live table of the frames on the bus, like `cantools monitor`.

Per message: ID, name, frame count, rate over the last second, E2E state and error counts, and the last
good decoded signal values in DBC units. Frames whose ID the contract does not know are counted by ID.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field

import can
from rich.console import Console
from rich.live import Live
from rich.table import Table

from hil.core.codec import Codec, RxMonitor


@dataclass
class _Seen:
    count: int = 0
    times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2000))
    last_data: bytes = b""


class BusView:
    """Accumulates what was seen; `table()` renders it. Pure apart from the timestamps it is given."""

    def __init__(self, codec: Codec):
        self.codec = codec
        self.rx = RxMonitor(codec)
        self.seen: dict[int, _Seen] = collections.defaultdict(_Seen)
        self.xcp_ids = {s.frame_id for s in codec.specs.values() if not s.protected}
        self.error_frames = 0

    def add(self, msg: can.Message, t_ns: int) -> None:
        if msg.is_error_frame:   # its ID holds error classes, not a message's ID
            self.error_frames += 1
            return
        seen = self.seen[msg.arbitration_id]
        seen.count += 1
        seen.times.append(t_ns)
        seen.last_data = bytes(msg.data)
        if msg.arbitration_id not in self.xcp_ids:
            self.rx.feed(msg.arbitration_id, msg.data, t_ns)

    def rate_hz(self, frame_id: int, t_ns: int, window_ns: int = 1_000_000_000) -> float:
        times = self.seen[frame_id].times
        n = sum(1 for t in times if t_ns - t <= window_ns)
        return n / (window_ns / 1e9)

    def table(self, t_ns: int, max_signals: int = 6) -> Table:
        self.rx.poll(t_ns)
        table = Table(title="CAN bus", expand=False, header_style="bold")
        for col, justify in (("ID", "right"), ("Message", "left"), ("Count", "right"), ("Hz", "right"),
                             ("E2E", "left"), ("Errors", "left"), ("Signals", "left")):
            table.add_column(col, justify=justify, no_wrap=col != "Signals")
        for frame_id in sorted(self.seen):
            seen = self.seen[frame_id]
            spec = self.codec.by_id.get(frame_id)
            state = self.rx.states.get(spec.name) if spec else None
            if state is None:
                name = spec.name if spec else "(unknown)"
                table.add_row(f"0x{frame_id:03X}", name, str(seen.count), f"{self.rate_hz(frame_id, t_ns):.0f}",
                              "-", "-", seen.last_data.hex(" ").upper())
                continue
            errors = ", ".join(f"{k} {v}" for k, v in state.errors.items() if v)
            if state.timeouts:
                errors = ", ".join(filter(None, [errors, f"timeout {state.timeouts}"]))
            valid = "[green]valid[/]" if state.valid else "[red]INVALID[/]"
            sigs = "  ".join(f"{n}={v:g}" for n, v in list(state.values.items())[:max_signals])
            table.add_row(f"0x{frame_id:03X}", spec.name, str(seen.count), f"{self.rate_hz(frame_id, t_ns):.0f}",
                          valid, errors or "-", sigs)
        totals = self.rx.error_totals()
        table.caption = "E2E totals: " + ", ".join(f"{k} {v}" for k, v in totals.items()) + (
            f"; unknown IDs {self.rx.unknown_id}" if self.rx.unknown_id else "") + (
            f"; error frames {self.error_frames}" if self.error_frames else "")
        return table


def monitor(bus: can.BusABC, codec: Codec, *, duration_s: float | None, live: bool,
            console: Console | None = None) -> BusView:
    console = console or Console()
    view = BusView(codec)
    start = time.monotonic()
    end = None if duration_s is None else start + duration_s

    def pump(until: float) -> None:
        while True:
            now = time.monotonic()
            if now >= until:
                return
            msg = bus.recv(min(0.05, until - now))
            if msg is not None:
                view.add(msg, time.monotonic_ns())

    if live:
        with Live(view.table(time.monotonic_ns()), console=console, refresh_per_second=4) as screen:
            while end is None or time.monotonic() < end:
                pump(min(time.monotonic() + 0.25, end) if end else time.monotonic() + 0.25)
                screen.update(view.table(time.monotonic_ns()))
    else:
        pump(end if end is not None else start + 2.0)
        console.print(view.table(time.monotonic_ns()))
    return view
