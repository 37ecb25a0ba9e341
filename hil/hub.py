"""The loopback CAN hub: python-can-remote's server over an in-process virtual bus.

On kernels without CAN this hub is the shared bus between processes. Every client connection gets its
own python-can `virtual` bus on one channel inside the hub process, so a frame sent by one client
reaches every other client and is not echoed to its sender, as on a real bus.

It binds 127.0.0.1 unless told otherwise; python-can-remote's own CLI would listen on 0.0.0.0 and force
DEBUG logging, which is why the project starts the server itself.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import signal
import socket
import sys
import threading

from hil import argtypes
from hil.security import warn_exposed

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 54701

log = logging.getLogger("hil.hub")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def hub_url(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> str:
    return f"ws://{host}:{port}/"


def hub_reachable(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, timeout_s: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def make_server(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_remote: bool = False):
    """Create (but do not start) the hub server. Raises ValueError for a non-loopback host."""
    if not is_loopback(host) and not allow_remote:
        raise ValueError(f"refusing to listen on non-loopback address {host!r} (pass --allow-remote)")
    from can_remote.server import RemoteServer  # why: ~0.15 s, only the hub process serves; its probes do not

    for name in ("can_remote", "can_remote.server", "can_remote.protocol"):
        logging.getLogger(name).setLevel(logging.WARNING)

    class Server(RemoteServer):
        # socketserver's backlog is 5. Every client of a restarted hub probes it every few ms until it accepts:
        # a full queue drops their SYNs, and the kernel retries one only after a second (seen: one service
        # reconnected 0.5 s after the others).
        request_queue_size = 128

    # A virtual channel per hub port, so two hubs in one process never share frames.
    return Server(host, port, channel=f"hil-hub-{port}", bustype="virtual")


def serve(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, allow_remote: bool = False,
          ready: threading.Event | None = None) -> None:
    server = make_server(host, port, allow_remote=allow_remote)

    def stop(*_):
        threading.Thread(target=server.shutdown, daemon=True).start()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
    log.info("CAN hub listening on %s", hub_url(host, server.server_port))
    if ready is not None:
        ready.set()
    try:
        server.serve_forever(poll_interval=0.1)
    finally:
        server.server_close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=DEFAULT_HOST, help=f"address to listen on (default {DEFAULT_HOST})")
    parser.add_argument("--port", type=argtypes.port, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT})")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback --host (the hub has no authentication)")


def _realtime() -> None:
    """The hub relays every frame of the loop: it runs at the services' SCHED_FIFO priority where permitted
    (as an ordinary process it delayed frames by up to ~30 ms under load while the services ran on time)."""
    from hil.timing import BUS_FIFO_PRIORITY, realtime_setup  # why: numpy (~0.1 s), for the serving hub only

    setup = realtime_setup(fifo_priority=BUS_FIFO_PRIORITY, freeze_gc=False)
    for notice in setup.notices:
        log.warning("%s", notice)
    log.info("real time: %s", setup.summary())


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if hub_reachable(args.host, args.port):
        print(f"hil bus up: a hub already answers on {hub_url(args.host, args.port)}", file=sys.stderr)
        return 1
    _realtime()
    if not is_loopback(args.host) and args.allow_remote:
        warn_exposed("hil bus up", [f"CAN hub {hub_url(args.host, args.port)} (python-can-remote: NO "
                                    "authentication, whoever reaches this port shares the bus)"])
    try:
        serve(args.host, args.port, allow_remote=args.allow_remote)
    except ValueError as exc:
        print(f"hil bus up: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"hil bus up: cannot listen on {args.host}:{args.port}: {exc.strerror}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hil.hub", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
