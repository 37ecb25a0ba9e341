"""A client of the loopback hub that survives a hub restart, as the local bus client survives its broker's.

python-can-remote's `RemoteBus` raises `WebsocketClosed` from every receive once the hub has gone, and a send
on the dead socket is lost without a word; a service on it would crash or talk to nobody. `HubBus` wraps it: when
the connection is lost it closes it, and for `reconnect_s` keeps trying to open a new one every
`RECONNECT_POLL_S`. Meanwhile receives return nothing and sends are dropped, counted in `frames_dropped_offline`
(a CAN controller off the bus loses them too); once the hub has been gone longer than `reconnect_s` a receive
raises `can.CanOperationError`. The first connection must succeed at once, as before.
"""

from __future__ import annotations

import contextlib
import logging
import time

import can

from hil.localbus import DEFAULT_RECONNECT_S

RECONNECT_POLL_S = 0.01   # a refused connect costs microseconds; a restarted hub is found within a cycle

log = logging.getLogger(__name__)


def _lost_errors() -> tuple[type[BaseException], ...]:
    from can_remote.protocol import RemoteError
    from can_remote.websocket import WebsocketClosed

    return (WebsocketClosed, RemoteError, OSError, can.CanError)


class HubBus(can.BusABC):
    """python-can-remote's client on `url`, reconnecting after the hub restarts (module docstring)."""

    def __init__(self, url: str, *, reconnect_s: float = DEFAULT_RECONNECT_S, **kwargs):
        if not 0.0 <= reconnect_s <= 86_400:
            raise ValueError(f"reconnect_s {reconnect_s} not in [0, 86400] s")
        self.url = url
        self._reconnect_s = float(reconnect_s)
        self._errors = _lost_errors()
        self._down_since: float | None = None
        self._next_try = 0.0
        self.reconnects = 0
        self.frames_dropped_offline = 0
        self._bus: can.BusABC | None = self._connect()
        self.channel_info = f"hil hub client {url}"
        super().__init__(url, **kwargs)

    def _connect(self) -> can.BusABC:
        return can.Bus(interface="remote", channel=self.url)

    @property
    def connected(self) -> bool:
        return self._bus is not None

    def _lost(self, why: BaseException) -> None:
        if self._reconnect_s <= 0:
            raise can.CanOperationError(f"the CAN hub at {self.url} went away: {why}") from why
        self._close_inner()
        self._down_since = time.monotonic()
        self._next_try = 0.0
        log.warning("the CAN hub at %s went away (%s); reconnecting for up to %g s", self.url, why,
                    self._reconnect_s)

    def _close_inner(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except self._errors:
                # RemoteBus.shutdown raises on a dead socket before it marks itself shut down, and its __del__
                # would try (and raise) again; close the socket and mark it so that it does not.
                with contextlib.suppress(OSError):
                    bus.socket.close()
                bus._is_shutdown = True

    def _ensure(self) -> bool:
        """Connected, or reconnected now (tried at most every RECONNECT_POLL_S); raises once the hub has been gone
        for longer than reconnect_s."""
        if self._bus is not None:
            return True
        now = time.monotonic()
        if now - self._down_since > self._reconnect_s:
            raise can.CanOperationError(f"the CAN hub at {self.url} has been gone for {now - self._down_since:.0f} s")
        if now < self._next_try:
            return False
        self._next_try = now + RECONNECT_POLL_S
        try:
            self._bus = self._connect()
        except self._errors:
            return False
        self.reconnects += 1
        log.warning("reconnected to the CAN hub at %s after %.3f s", self.url, now - self._down_since)
        self._down_since = None
        return True

    def fileno(self) -> int:
        return self._bus.fileno() if self._bus is not None else -1

    def _recv_internal(self, timeout: float | None):
        if not self._ensure():
            # Wait for the next reconnection attempt (or the timeout); python-can's recv() calls again for the
            # rest of its timeout.
            wait = max(self._next_try - time.monotonic(), 0.0)
            time.sleep(wait if timeout is None else min(wait, timeout))
            return None, False
        try:
            msg = self._bus.recv(timeout)
        except self._errors as exc:
            self._lost(exc)
            return None, False
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._ensure():
            self.frames_dropped_offline += 1
            return
        try:
            self._bus.send(msg, timeout)
        except self._errors as exc:
            self._lost(exc)
            self.frames_dropped_offline += 1

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._close_inner()
