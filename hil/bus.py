"""Bus backends, chosen by configuration, with one python-can `BusABC` code path above them.

- `socketcan`: a kernel CAN interface (default `vcan0`);
- `hub`: the loopback hub (`hil.hub`, python-can-remote), started on demand when nothing answers on its port;
- `local`: SocketCAN frame records over a Unix-domain socket (`hil.localbus`), started on demand: the
  fast path for lockstep on one machine; at a bit rate above 0 a bit-timed classic CAN bus (arbitration, wire
  time, error confinement), at 0 an instant relay;
- `virtual`: python-can's in-process bus, for single-process runs and tests;
- `auto`: socketcan when the interface exists and the kernel has CAN, else the local bus (it holds the cycle;
  the hub's websocket hop does not, see README "Timing").
"""

from __future__ import annotations

import errno
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hil import argtypes, supervise
from hil.hub import DEFAULT_HOST, DEFAULT_PORT, hub_reachable, hub_url, is_loopback

if TYPE_CHECKING:
    import can

# python-can (and the local bus and hub client built on it) is imported where a bus is opened: a command's
# parser takes the bus options from here, and `hil X --help` should not pay for python-can.


class BusError(RuntimeError):
    """A bus could not be opened; the message says why and what to do."""


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    backend: str = "auto"
    channel: str = "vcan0"
    hub_host: str = DEFAULT_HOST
    hub_port: int = DEFAULT_PORT
    autostart_hub: bool = True
    allow_remote_hub: bool = False  # connect to a hub beyond loopback (python-can-remote has no authentication)
    # Local bus: the bit rate asked for (bit/s, 0: the instant relay). None: join a broker at whatever it runs,
    # and start one at `start_bitrate_bps`. Other backends: the interface's business, not ours.
    bitrate_bps: int | None = None
    start_bitrate_bps: int = 0
    node_name: str | None = None  # local bus: this process's node name (default: the program's)
    receive_spin_us: int = 0      # local bus: poll this long before blocking in a receive (lockstep)

    @property
    def broker_bitrate_bps(self) -> int:
        """The bit rate of a local broker started for this configuration."""
        return self.start_bitrate_bps if self.bitrate_bps is None else self.bitrate_bps

    def __post_init__(self):
        if self.backend not in ("auto", *BACKENDS):
            raise ValueError(f"unknown bus backend {self.backend!r}; choose from auto, {', '.join(BACKENDS)}")
        if not 0 < self.hub_port < 65536:
            raise ValueError(f"hub_port {self.hub_port} is not a TCP port")
        if not 0 <= self.receive_spin_us <= 100_000:
            raise ValueError(f"receive_spin_us {self.receive_spin_us} not in [0, 100000]")
        for name in ("bitrate_bps", "start_bitrate_bps"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= argtypes.MAX_BITRATE_BPS:
                raise ValueError(f"{name} {value} not in [0, {argtypes.MAX_BITRATE_BPS}] bit/s")


def kernel_has_can() -> bool:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError):
        return False
    s.close()
    return True


def interface_exists(name: str) -> bool:
    return os.path.exists(f"/sys/class/net/{name}")


def resolve_backend(config: BusConfig) -> str:
    if config.backend != "auto":
        return config.backend
    # Without kernel CAN the local bus is the default: it holds the 10 ms cycle (hil bench latency: end-to-end
    # p99 1.5 ms, no degraded cycle), where the hub's websocket hop does not (p99 5.8 ms). The hub stays for
    # buses that span machines (TCP) and for tools that speak python-can-remote.
    return "socketcan" if kernel_has_can() and interface_exists(config.channel) else "local"


class BrokerProcess:
    """A bus broker (the hub or the local bus) this process started; stopped by its PID on close."""

    def __init__(self, argv: list[str], reachable: Callable[[], bool], where: str, timeout_s: float = 10.0, *,
                 watches_stdin: bool = False):
        # Either way the broker ends when this process dies: the local bus watches its stdin lifeline itself,
        # anything else runs under hil.proc's watch of it.
        self.child = supervise.start("broker", supervise.module_argv(*argv, lifeline=not watches_stdin),
                                     stdout=supervise.DEVNULL, stderr=supervise.LINES, new_session=False)
        self.proc = self.child.proc
        deadline = time.monotonic() + timeout_s
        while not reachable():
            if self.proc.poll() is not None:
                self.child.reap(0)
                if reachable():
                    break  # another process won the race to start it
                raise BusError(f"the CAN bus broker did not start at {where}: "
                               f"{self.child.tail(1000).strip() or 'exited'}")
            if time.monotonic() > deadline:
                self.close()
                raise BusError(f"the CAN bus broker did not answer at {where} within {timeout_s:.0f} s")
            time.sleep(0.02)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def close(self) -> None:
        self.child.stop(timeout_s=5)


class HubProcess(BrokerProcess):
    """The loopback python-can-remote hub, started here."""

    def __init__(self, host: str, port: int, timeout_s: float = 10.0):
        super().__init__(["hil.hub", "--host", host, "--port", str(port)], lambda: hub_reachable(host, port),
                         f"{host}:{port}", timeout_s)


class LocalBrokerProcess(BrokerProcess):
    """The local bus broker for `channel`, started here: instant (bit rate 0) or timed (hil.localbroker's
    options: each node's transmit queue, the restart delay after bus-off, the faults' seed)."""

    def __init__(self, channel: str, timeout_s: float = 10.0, *, bitrate_bps: int = 0,
                 tx_queue_frames: int | None = None, restart_ms: int | None = None, seed: int | None = None):
        from hil import localbus  # why: start-up time

        timed = [f"--{opt}={value}" for opt, value in (("tx-queue", tx_queue_frames), ("restart-ms", restart_ms),
                                                       ("seed", seed)) if value is not None]
        super().__init__(["hil.localbus", "--channel", channel, "--bitrate", str(bitrate_bps), *timed,
                          "--stdin-lifeline"],
                         lambda: localbus.broker_reachable(channel),
                         str(localbus.socket_path(channel)), timeout_s, watches_stdin=True)
        self.bitrate_bps = bitrate_bps


def _open_socketcan(config: BusConfig) -> can.BusABC:
    import can  # why: start-up time

    if not kernel_has_can():
        raise BusError("this kernel has no CAN support (socket(AF_CAN) fails); use the loopback hub "
                       "(--bus hub, `hil bus up`) or run inside the QEMU guest (deploy/qemu/vcan-run)")
    if not interface_exists(config.channel):
        raise BusError(f"CAN interface {config.channel!r} does not exist; create it with deploy/vcan-up")
    return can.Bus(interface="socketcan", channel=config.channel)


def _remote_hub_refused(host: str) -> BusError:
    return BusError(f"hub host {host!r} is not a loopback address; pass --hub-remote to use a hub on another "
                    "machine on purpose (python-can-remote has no authentication: whoever reaches its port shares "
                    "the bus)")


def _open_hub(config: BusConfig) -> can.BusABC:
    import can  # why: start-up time

    from hil.hubclient import HubBus  # why: start-up time

    if not is_loopback(config.hub_host) and not config.allow_remote_hub:
        raise _remote_hub_refused(config.hub_host)
    try:
        return HubBus(hub_url(config.hub_host, config.hub_port))
    except (OSError, can.CanError) as exc:
        raise BusError(f"cannot connect to the CAN hub at {hub_url(config.hub_host, config.hub_port)}: "
                       f"{exc}; start it with `hil bus up`") from exc


def _open_local(config: BusConfig) -> can.BusABC:
    import can  # why: start-up time

    from hil import localbus  # why: start-up time

    try:
        return localbus.LocalBus(config.channel, receive_spin_s=config.receive_spin_us * 1e-6,
                                 node_name=config.node_name, bus_bitrate=config.bitrate_bps)
    except (ValueError, can.CanError) as exc:
        raise BusError(str(exc)) from exc


def _open_virtual(config: BusConfig) -> can.BusABC:
    import can  # why: start-up time

    return can.Bus(interface="virtual", channel=config.channel)


BACKENDS: dict[str, Callable[[BusConfig], can.BusABC]] = {
    "socketcan": _open_socketcan,
    "hub": _open_hub,
    "local": _open_local,
    "virtual": _open_virtual,
}


class BusHandle:
    """An open bus and whatever was started for it. Use as a context manager."""

    def __init__(self, bus: can.BusABC, backend: str, hub: BrokerProcess | None = None):
        self.bus = bus
        self.backend = backend
        self.hub = hub

    def close(self) -> None:
        try:
            self.bus.shutdown()
        finally:
            if self.hub is not None:
                self.hub.close()

    def __enter__(self) -> BusHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def ensure_broker(config: BusConfig) -> BrokerProcess | None:
    """Start the broker the configured backend needs (hub or local bus) when none answers and autostart is
    on; returns the process started here, or None. Does not connect, so it adds no reader to the bus."""
    from hil import localbus  # why: start-up time


    backend = resolve_backend(config)
    if not config.autostart_hub:
        return None
    if backend == "hub" and not hub_reachable(config.hub_host, config.hub_port):
        if not is_loopback(config.hub_host):
            if not config.allow_remote_hub:
                raise _remote_hub_refused(config.hub_host)
            raise BusError(f"no CAN hub answers at {config.hub_host}:{config.hub_port}; a hub beyond loopback is "
                           "never started here: start it there (`hil bus up --host ADDR --allow-remote`)")
        return HubProcess(config.hub_host, config.hub_port)
    if backend == "local" and not localbus.broker_reachable(config.channel):
        try:
            localbus.socket_path(config.channel)
        except ValueError as exc:
            raise BusError(str(exc)) from exc
        return LocalBrokerProcess(config.channel, bitrate_bps=config.broker_bitrate_bps)
    return None


def open_bus(config: BusConfig | None = None) -> BusHandle:
    config = config or BusConfig()
    backend = resolve_backend(config)
    hub = ensure_broker(config)
    try:
        bus = BACKENDS[backend](config)
    except BaseException:
        if hub is not None:
            hub.close()
        raise
    return BusHandle(bus, backend, hub)


def _enobufs(exc: BaseException) -> bool:
    return getattr(exc, "error_code", None) == errno.ENOBUFS


def send_burst(bus: can.BusABC, msgs: list[can.Message]) -> int:
    """Send a cycle's frames in order: in one write where the bus can (the local bus), else one by one.
    Returns how many the transmit queue refused (ENOBUFS, as SocketCAN's send fails when its queue is full);
    every other error is raised."""
    burst = getattr(bus, "send_burst", None)
    if burst is not None:
        try:
            burst(msgs)
        except Exception as exc:
            if not _enobufs(exc):
                raise
            return getattr(exc, "refused", len(msgs))
        return 0
    refused = 0
    for msg in msgs:
        try:
            bus.send(msg)
        except Exception as exc:
            if not _enobufs(exc):
                raise
            refused += 1
    return refused


BITRATE_REALTIME_BPS = 500_000   # a real-time run's local bus, as the contract's CAN bus


def add_bus_arguments(parser, *, bitrate: bool = True) -> None:
    """The bus options every command that touches the bus takes (`bitrate=False` where the command's own
    --bitrate means something else)."""
    parser.add_argument("--bus", default="auto", choices=["auto", *BACKENDS],
                        help="bus backend (default auto: socketcan if the interface exists, else the local bus)")
    parser.add_argument("--channel", default="vcan0", type=argtypes.channel_name,
                        help="socketcan interface, local bus name or socket path, or virtual channel (default vcan0)")
    parser.add_argument("--hub-host", default=DEFAULT_HOST, help=f"hub address (default {DEFAULT_HOST})")
    parser.add_argument("--hub-port", type=argtypes.port, default=DEFAULT_PORT,
                        help=f"hub port (default {DEFAULT_PORT})")
    parser.add_argument("--hub-remote", action="store_true",
                        help="allow a --hub-host beyond loopback (a hub on another machine; python-can-remote has "
                             "no authentication)")
    parser.add_argument("--no-autostart-hub", action="store_true",
                        help="fail instead of starting a hub or local broker when none answers")
    parser.add_argument("--receive-spin-us", type=argtypes.number(int, lo=0, hi=10_000, unit="us"), default=0,
                        metavar="US",
                        help="local bus: poll this long before blocking in a receive, which keeps a lockstep "
                             "peer's CPU awake between answers at the cost of a busy core (default 0)")
    if bitrate:
        parser.add_argument("--bitrate", dest="bus_bitrate", type=argtypes.bitrate, metavar="BPS",
                            help=f"local bus: bit rate in bit/s, {argtypes.bitrate.span}; 0 relays every frame at "
                                 "once, above 0 the broker runs a bit-timed classic CAN bus (arbitration, wire time, "
                                 f"error frames). A bus started here runs at {BITRATE_REALTIME_BPS} in real time and "
                                 "0 in lockstep; without this option a running bus is joined at whatever it runs, "
                                 "with it a bus at another rate is refused. On socketcan (vcan0, can0) the bit rate "
                                 "is the interface's business (ip link), and the hub has none")


def bus_argv(config: BusConfig, backend: str) -> list[str]:
    """The bus options that make a child service join `config`'s bus (resolved to `backend`) without starting
    a broker of its own: the inverse of `bus_config_from_args`."""
    return ["--bus", backend, "--channel", config.channel, "--hub-host", config.hub_host,
            "--hub-port", str(config.hub_port), "--no-autostart-hub", "--receive-spin-us", str(config.receive_spin_us),
            *(["--hub-remote"] if config.allow_remote_hub else []),
            *(["--bitrate", str(config.bitrate_bps)] if config.bitrate_bps is not None else [])]


def bus_config_from_args(args, *, lockstep: bool | None = None, node_name: str | None = None) -> BusConfig:
    """The bus of a command's options. `lockstep` says the command's clock (True, False; None for a tool
    with none): a bus it starts runs at 0 in lockstep and at BITRATE_REALTIME_BPS in real time."""
    return BusConfig(backend=args.bus, channel=args.channel, hub_host=args.hub_host, hub_port=args.hub_port,
                     autostart_hub=not args.no_autostart_hub, receive_spin_us=args.receive_spin_us,
                     allow_remote_hub=getattr(args, "hub_remote", False),
                     bitrate_bps=getattr(args, "bus_bitrate", None),
                     start_bitrate_bps=0 if lockstep in (True, None) else BITRATE_REALTIME_BPS, node_name=node_name)
