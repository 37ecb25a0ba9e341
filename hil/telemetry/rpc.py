"""Request/reply over Zenoh queryables with typed payloads (run control, calibration).

``serve(session, topic, handler)`` declares a queryable whose Zenoh callback only enqueues the query;
a worker thread decodes the request, calls ``handler(request) -> reply`` and replies. A handler may
take its time (the calibration ``set`` waits for a cycle-boundary commit) without holding a Zenoh
thread. A handler raises ``RequestRefused`` (or ``ValueError``) to answer with an error reply; a
malformed request is answered with an error too, never silently ignored.

``call(session, topic, request, timeout_s)`` sends one query with ``CongestionControl.BLOCK`` and
returns the decoded reply, or raises ``RemoteError`` (the server refused: its message) or
``RequestTimeout`` (no server answered).

The token (hil.security): a server given one (by default ``HIL_TOKEN``, read when it is created) refuses every
request whose attachment does not carry it, answering "unauthorised" and counting it in ``unauthorised``; a
caller with a token (by default ``HIL_TOKEN``) sends it as the query's attachment. Zenoh's own user/password
authentication (hil.telemetry.session) already keeps peers without the token off the links; this check keeps a
request that reached the session some other way (a tool given the wrong token, a bridge) from acting.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable

import msgspec
import zenoh

from hil import security
from hil.telemetry import payloads as p
from hil.telemetry.topics import Kind, Topic

log = logging.getLogger(__name__)


class _FromEnv:
    def __repr__(self) -> str:
        return f"${security.TOKEN_ENV}"


FROM_ENV = _FromEnv()


def _token(token: object) -> str | None:
    if token is FROM_ENV:
        return security.env_token()
    return security.check_token(str(token), "token") if token else None


class RequestRefused(Exception):
    """Raised by a handler: the request is understood but refused; the message goes to the caller."""


class RemoteError(RuntimeError):
    """The server answered with an error."""


class RequestTimeout(TimeoutError):
    """No reply within the timeout (server not running, not connected, or too slow)."""


class Server:
    """A queryable on ``topic`` served by one worker thread (requests are handled in arrival order)."""

    def __init__(
        self,
        session: zenoh.Session,
        topic: Topic,
        handler: Callable[[msgspec.Struct], msgspec.Struct],
        *,
        key: str | None = None,
        capacity: int = 256,
        token: object = FROM_ENV,
    ) -> None:
        if topic.kind is not Kind.QUERY:
            raise ValueError(f"{topic.name} is not a query topic")
        self.topic = topic
        self.key = key or topic.key
        self._handler = handler
        self._token = _token(token)
        self._queue: queue.Queue = queue.Queue(maxsize=capacity)
        self.handled = 0
        self.refused = 0
        self.unauthorised = 0  # requests refused for a missing or wrong token (also counted in ``refused``)
        self._thread = threading.Thread(target=self._run, name=f"rpc-{topic.name}", daemon=True)
        self._thread.start()
        self._qbl = session.declare_queryable(self.key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:  # Zenoh thread: hand over and return
        try:
            self._queue.put_nowait(query)
        except queue.Full:
            query.reply_err(p.encode(p.CalibError(timestamp_ns=time.monotonic_ns(), op=self.topic.name,
                                                  error="server busy: request queue full")))

    def _run(self) -> None:
        while True:
            query = self._queue.get()
            if query is None:
                return
            try:
                self._serve(query)
            except Exception:  # never let one request kill the server
                log.exception("rpc %s: handler crashed", self.topic.name)
            finally:
                query.drop()

    def _serve(self, query: zenoh.Query) -> None:
        op = self.topic.name
        if self._token is not None:
            att = query.attachment
            if not security.tokens_equal(att.to_bytes() if att is not None else None, self._token):
                self.refused += 1
                self.unauthorised += 1
                log.warning("rpc %s: request without the right token refused (%d so far)", op, self.unauthorised)
                query.reply_err(p.encode(p.CalibError(
                    timestamp_ns=time.monotonic_ns(), op=op,
                    error=f"unauthorised: {self.key} needs the shared token (set {security.TOKEN_ENV} or pass "
                          "--token-file FILE)")))
                return
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            if not raw:
                raise p.PayloadError(f"empty {self.topic.payload.__name__} request on {self.key}")
            request = self.topic.decode(raw)
            reply = self._handler(request)
            if not isinstance(reply, self.topic.reply):
                raise TypeError(f"handler returned {type(reply).__name__}, expected {self.topic.reply.__name__}")
        except (RequestRefused, ValueError, p.PayloadError) as exc:
            self.refused += 1
            query.reply_err(p.encode(p.CalibError(timestamp_ns=time.monotonic_ns(), op=op, error=str(exc))))
            return
        except Exception as exc:
            self.refused += 1
            log.exception("rpc %s: handler error", op)
            query.reply_err(p.encode(p.CalibError(timestamp_ns=time.monotonic_ns(), op=op,
                                                  error=f"internal error: {type(exc).__name__}: {exc}")))
            return
        self.handled += 1
        query.reply(self.key, p.encode(reply))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._qbl.undeclare()
        self._queue.put(None)
        self._thread.join(2.0)


def call(
    session: zenoh.Session, topic: Topic, request: msgspec.Struct, *, timeout_s: float = 2.0, key: str | None = None,
    token: object = FROM_ENV,
) -> msgspec.Struct:
    """One request, one reply (the first if several servers answer). ``token`` goes along as the attachment."""
    if topic.kind is not Kind.QUERY:
        raise ValueError(f"{topic.name} is not a query topic")
    if not isinstance(request, topic.payload):
        raise TypeError(f"{topic.name} takes {topic.payload.__name__}, got {type(request).__name__}")
    key = key or topic.key
    secret = _token(token)
    extra = {"attachment": secret.encode()} if secret is not None else {}
    replies = session.get(key, payload=p.encode(request), timeout=timeout_s,
                          congestion_control=zenoh.CongestionControl.BLOCK, priority=topic.priority,
                          target=zenoh.QueryTarget.ALL, **extra)
    for reply in replies:
        if reply.ok is not None:
            return p.decode(reply.ok.payload.to_bytes(), topic.reply, topic=key)
        err = reply.err
        raw = err.payload.to_bytes()
        try:
            msg = p.decode(raw, p.CalibError).error
        except p.PayloadError:
            msg = raw.decode("utf-8", "replace")  # e.g. zenoh's own "Timeout" error reply
        if msg.strip().lower() == "timeout":
            break
        raise RemoteError(f"{key}: {msg}")
    raise RequestTimeout(f"no reply on {key} within {timeout_s:g} s (is the service running and connected?)")
