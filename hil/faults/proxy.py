"""`hil inject`: a fault-injecting proxy in front of one service.

The service runs on a private local bus (`--service-channel`); the proxy joins that bus and the main one and relays
every frame between them through the pure `FaultInjector` (hil.faults.core), so a dropped or silenced frame is
really gone for the service behind the proxy, a delayed one really comes late, and the rest of the bus sees the
service's own frames unchanged unless a fault targets them. Frames a fault generates (babble, unknown IDs) go to the
service (`--inject-to service`, default) or onto the main bus.

Time: in real time a fault window counts from the first frame the proxy relays; with `--lockstep` it counts in the
plant's cycles (cycle x 10 ms, read from PLANT_STATUS on the way through), so a lockstep fault run is deterministic.
Each frame is attributed to a plant cycle: the plant's frames to the cycle their PLANT_STATUS closes, the
controller's to the cycle they answer. `--log FILE` writes one JSON line per altered frame (cycle, ID, kind) when
the proxy stops, and the proxy prints READY once both buses are open and a JSON summary at the end.

Bus faults (biterr, busoff, stuck, saturate: hil.faults.core.wirefaults) need no proxy: they act on the wire of the
main bus, a timed local bus, whose broker gets each one through its control socket when its window opens
(hil.faults.wire), counted from the first frame seen on the main bus. Before anything runs, a bus that is not a
timed local bus, or a node that is not on it, ends `hil inject` with exit code 2. Each request sent is printed as a
JSON line `{"sent": ...}` with the broker's answer (and goes to `--log`); with only bus faults, `hil inject` joins the
main bus as a listener and ends once every request is sent (exit 1 when the broker refused one at its time). Their
randomness is the broker's (its --seed).
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import sys
import threading
import time
from dataclasses import dataclass, field

import can

from hil import argtypes
from hil.bus import (
    BusConfig,
    BusError,
    add_bus_arguments,
    bus_config_from_args,
    ensure_broker,
    open_bus,
    resolve_backend,
)
from hil.contract import load_codec
from hil.core.codec import Codec
from hil.faults.core import KINDS, SPEC_HELP, WIRE_KINDS, FaultInjector, FaultSpecError, Frame, WireFault, parse_fault
from hil.faults.core.injector import CYCLE_NS
from hil.faults.wire import WireFaultError, WireInjector
from hil.proc import stop_on_signals


class CycleClock:
    """Plant-cycle attribution of frames and the injector's time (see module doc)."""

    def __init__(self, codec: Codec, *, lockstep: bool, now_ns=time.monotonic_ns, on_start=None):
        spec = codec.spec("PLANT_STATUS")
        self.status_id = spec.frame_id
        self.plant_ids = {s.frame_id for s in codec.sent_by("PLANT")}
        _, self._start, self._length, self._mask, _ = next(
            f for f in codec.layouts["PLANT_STATUS"].fields if f[0] == "CycleCounter")
        self.lockstep = lockstep
        self.now_ns = now_ns
        self.cycle = -1          # the last PLANT_STATUS's cycle, unwrapped
        self.t0_ns: int | None = None
        self.on_start = on_start   # called once with t0_ns, at the first frame

    def observe(self, can_id: int, data: bytes) -> int:
        """The plant cycle `can_id`'s frame belongs to (updating on PLANT_STATUS)."""
        if self.t0_ns is None:
            self.t0_ns = self.now_ns()
            if self.on_start is not None:
                self.on_start(self.t0_ns)
        if can_id == self.status_id and len(data) == 8:
            counter = (int.from_bytes(data, "little") >> self._start) & self._mask
            if self.cycle < 0:
                self.cycle = counter
            else:
                delta = (counter - self.cycle) % 65536
                self.cycle = self.cycle + delta if delta < 32768 else counter  # a restarted plant counts anew
            return self.cycle
        return self.cycle + 1 if can_id in self.plant_ids else max(self.cycle, 0)

    def t_ns(self, cycle: int | None = None) -> int:
        if self.lockstep:
            return max(self.cycle + 1 if cycle is None else cycle, 0) * CYCLE_NS
        return 0 if self.t0_ns is None else self.now_ns() - self.t0_ns


@dataclass
class DirectionStats:
    frames_in: int = 0
    frames_out: int = 0


@dataclass
class Proxy:
    """Relays frames between `service` (the private bus) and `main`, through `injector`."""

    service: can.BusABC
    main: can.BusABC
    injector: FaultInjector
    clock: CycleClock
    inject_to_service: bool = True
    log: list[dict] = field(default_factory=list)
    stats: dict = field(default_factory=lambda: {"to_service": DirectionStats(), "to_bus": DirectionStats()})

    def __post_init__(self):
        self._lock = threading.Lock()
        self._held = {"to_service": [], "to_bus": []}   # heaps of (release_ns, seq, Frame)
        self._seq = itertools.count()

    def _record(self, first: int, cycle: int) -> None:
        for action in self.injector.log[first:]:
            self.log.append({"cycle": cycle, "t_ns": action.t_ns, "id": action.can_id, "kind": action.kind})

    def _send(self, bus: can.BusABC, frames: list[Frame], direction: str) -> None:
        if not frames:
            return
        msgs = [can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=f.is_extended) for f in frames]
        burst = getattr(bus, "send_burst", None)
        try:
            if burst is not None:
                burst(msgs)
            else:
                for m in msgs:
                    bus.send(m)
        except can.CanError:
            return   # the other side is gone for good: nothing to relay to
        self.stats[direction].frames_out += len(msgs)

    def _due(self, direction: str, t_ns: int) -> list[Frame]:
        heap, out = self._held[direction], []
        while heap and heap[0][0] <= t_ns:
            out.append(heapq.heappop(heap)[2])
        return out

    def _next_release_s(self, direction: str) -> float | None:
        heap = self._held[direction]
        if not heap or self.clock.lockstep:
            return None
        return max((heap[0][0] - self.clock.t_ns()) / 1e9, 0.0)

    def pump(self, src: can.BusABC, dst: can.BusABC, direction: str, stop: threading.Event) -> None:
        generates = self.injector.generates and (direction == "to_service") == self.inject_to_service
        while not stop.is_set():
            wait = 0.05
            release = self._next_release_s(direction)
            if release is not None:
                wait = min(wait, release)
            if generates and not self.clock.lockstep:
                wait = min(wait, 0.001)
            try:
                msg = src.recv(wait)
            except can.CanError as exc:
                print(f"hil inject: {exc}", file=sys.stderr)
                stop.set()
                return
            out: list[Frame] = []
            with self._lock:
                if msg is not None:
                    self.stats[direction].frames_in += 1
                    data = bytes(msg.data)
                    cycle = self.clock.observe(msg.arbitration_id, data)
                    t = self.clock.t_ns(cycle)
                    out += self._due(direction, t)
                    first = len(self.injector.log)
                    frames = self.injector.process(Frame(msg.arbitration_id, data, 0, msg.is_extended_id), t)
                    self._record(first, cycle)
                    for f in frames:
                        if f.release_ns > t:
                            heapq.heappush(self._held[direction], (f.release_ns, next(self._seq), f))
                        else:
                            out.append(f)
                else:
                    t = self.clock.t_ns()
                    out += self._due(direction, t)
                if generates and self.clock.t0_ns is not None:
                    first = len(self.injector.log)
                    out += self.injector.tick(t)
                    self._record(first, max(self.clock.cycle, 0))
            self._send(dst, out, direction)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--fault", action="append", default=[], metavar="SPEC",
                        help="a fault to inject (repeatable), e.g. drop:0x120:50%%@2s-4s; see below")
    parser.add_argument("--service-channel", type=argtypes.channel_name, metavar="NAME",
                        help="the private local bus of the service behind the proxy (its broker is started here "
                             "when none answers); the main bus is --bus/--channel")
    parser.add_argument("--inject-to", default="service", choices=["service", "bus"],
                        help="where generated frames (babble, unknown IDs) go (default service)")
    parser.add_argument("--lockstep", action="store_true",
                        help="count fault windows in plant cycles (x 10 ms) instead of wall time")
    parser.add_argument("--seed", type=argtypes.number(int, lo=0, hi=2**32 - 1), default=0, metavar="N",
                        help="seed of the random faults (default 0)")
    parser.add_argument("--duration", type=argtypes.seconds, metavar="S", help="stop after S seconds")
    parser.add_argument("--log", type=argtypes.output_path, metavar="FILE",
                        help="write one JSON line per altered frame here when stopping")
    add_bus_arguments(parser)


def epilog() -> str:
    return ("faults:\n" + "\n".join(f"  {text}" for text in KINDS.values())
            + "\n\nbus faults (a timed local bus, through its broker; no --service-channel needed):\n"
            + "\n".join(f"  {text}" for text in WIRE_KINDS.values()) + "\n\n" + SPEC_HELP + (
        "\nTARGET and ID are a CAN ID (0x120) or a message name (VEH_MOTION_1). NODE is a node of the bus "
        "(`hil bus ctl nodes`).\n"
        "Process faults (kill and restart a service or the broker), bad files and calibration requests are "
        "the campaign's (hil campaign)."))


def _wire_refusal(args) -> str | None:
    """Why bus faults cannot run with these options (None: they can, if the broker agrees: WireInjector.check)."""
    if args.lockstep:
        return ("bus faults act in the broker's wall-clock time, --lockstep counts plant cycles: run the services "
                "in real time on a timed local bus")
    backend = resolve_backend(bus_config_from_args(args))
    if backend != "local":
        return (f"bus faults need a timed local bus (--bus local); the {backend} bus has no wire model here (a "
                "real interface's errors are its own)")
    return None


def _start_wire(wire: WireInjector, stop: threading.Event, *, end_when_done: bool):
    """on_start for the first frame: the wire faults' thread, counting from it (see WireInjector.run)."""
    started: list[threading.Thread] = []

    def sent(entry: dict) -> None:
        print(json.dumps({"sent": entry}), flush=True)

    def go(t0_ns: int) -> None:
        def body() -> None:
            wire.run(t0_ns, stop, on_sent=sent)
            if end_when_done:
                stop.set()
        if not started:
            started.append(threading.Thread(target=body, daemon=True, name="wire-faults"))
            started[0].start()
    return go, started


def _listen(bus: can.BusABC, on_first, stop: threading.Event) -> None:
    """Only wire faults: the main bus's first frame starts their clock (as the proxy's first relayed frame)."""
    first = True
    while not stop.is_set():
        try:
            msg = bus.recv(0.05)
        except can.CanError as exc:
            print(f"hil inject: {exc}", file=sys.stderr)
            stop.set()
            return
        if first and msg is not None and not msg.is_error_frame:
            first = False
            on_first(time.monotonic_ns())


def _open_proxy(args):
    """(broker started for the service's bus or None, service bus, main bus); BusError/ValueError as they come."""
    broker = None
    try:
        broker = ensure_broker(BusConfig(backend="local", channel=args.service_channel))
        service = open_bus(BusConfig(backend="local", channel=args.service_channel, autostart_hub=False))
        try:
            main = open_bus(bus_config_from_args(args))
        except BaseException:
            service.close()
            raise
    except BaseException:
        if broker is not None:
            broker.close()
        raise
    return broker, service, main


def _check(args, faults) -> str | None:
    """Why these options and faults cannot run (None: they can)."""
    frame = [f for f in faults if not isinstance(f, WireFault)]
    if frame and not args.service_channel:
        return "--service-channel NAME is required (the private bus of the service behind the proxy)"
    if frame and args.service_channel == args.channel:
        return "--service-channel must differ from the main bus --channel"
    if len(frame) < len(faults):
        return _wire_refusal(args)
    return None


def run(args) -> int:
    if not args.fault:
        print("hil inject: give at least one --fault SPEC (see hil inject --help)", file=sys.stderr)
        return 2
    codec = load_codec()
    try:
        faults = [parse_fault(spec, codec) for spec in args.fault]
    except FaultSpecError as exc:
        print(f"hil inject: {exc}", file=sys.stderr)
        return 2
    why = _check(args, faults)
    frame = [f for f in faults if not isinstance(f, WireFault)]
    wire = WireInjector(args.channel, [f for f in faults if isinstance(f, WireFault)])
    if why is None and wire.faults:
        try:
            wire.check()
        except WireFaultError as exc:
            why = str(exc)
    if why is not None:
        print(f"hil inject: {why}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    on_first, wire_threads = _start_wire(wire, stop, end_when_done=not frame)
    on_start = on_first if wire.faults else None
    broker = proxy = None
    try:
        if frame:
            broker, service, main = _open_proxy(args)
            buses = [main, service]
        else:
            main = open_bus(bus_config_from_args(args, node_name="inject"))
            buses = [main]
    except (BusError, ValueError) as exc:
        print(f"hil inject: {exc}", file=sys.stderr)
        return 2
    if frame:
        proxy = Proxy(service.bus, main.bus, FaultInjector(frame, seed=args.seed),
                      CycleClock(codec, lockstep=args.lockstep, on_start=on_start),
                      inject_to_service=args.inject_to == "service")
        threads = [threading.Thread(target=proxy.pump, args=(main.bus, service.bus, "to_service", stop),
                                    daemon=True, name="to-service"),
                   threading.Thread(target=proxy.pump, args=(service.bus, main.bus, "to_bus", stop), daemon=True,
                                    name="to-bus")]
    else:
        threads = [threading.Thread(target=_listen, args=(main.bus, on_first, stop), daemon=True, name="listen")]
    for t in threads:
        t.start()
    print("READY", flush=True)
    try:
        stop.wait(args.duration)
    finally:
        stop.set()
        for t in threads + wire_threads:
            t.join(5)
        for handle in buses:
            handle.close()
        if broker is not None:
            broker.close()
    return _summary(args, proxy, wire)


def _summary(args, proxy: Proxy | None, wire: WireInjector) -> int:
    """The --log file and the JSON summary line; 1 when the broker refused a bus fault at its time."""
    frame_log = proxy.log if proxy is not None else []
    if args.log:
        with open(args.log, "w") as f:
            for entry in [*frame_log, *wire.log]:
                f.write(json.dumps(entry) + "\n")
    kinds: dict[str, int] = {}
    for entry in frame_log:
        kinds[entry["kind"]] = kinds.get(entry["kind"], 0) + 1
    stats = {k: v.__dict__ for k, v in proxy.stats.items()} if proxy is not None else {}
    print(json.dumps({"faults": args.fault, "altered": kinds, **stats, "wire": wire.log}), flush=True)
    refused = [e for e in wire.log if "error" in e]
    for e in refused:
        print(f"hil inject: the broker refused {e['fault']} at its time: {e['error']}", file=sys.stderr)
    return 1 if refused else 0
