"""The client of a local bus broker's control socket (`can-<name>.ctl` beside `can-<name>.sock`, mode 0600):
one JSON object per line each way. The server is hil.brokerctl.

Ops (`request(channel, op, **args)`; the functions below wrap them):

- `info`: bitrate_bps, tx_queue_frames, restart_ms, the broker's t_ns, clients, frames_relayed;
- `nodes`: per node its name, state (active, warning, passive, bus_off), tec, rec, queued (frames in its
  transmit FIFO), enobufs (frames the model refused), frames_in, records_dropped (its slow reading);
- `stats` (window_ms, default 1000): what the model counted from the bits actually sent (per ID frames and
  bits, busy time, error frames: hil.core.canbus's BusStats) and load_pct, the busy share of the last window;
- `fault`, kind `corrupt` (ids: IDs or DBC names; sender: a node; rate in (0, 1]; count; start_ms;
  duration_ms), `bus_off` (node: its next transmissions fail until it is off), `stuck_dominant` (start_ms,
  duration_ms), `babble` (id, dlc, start_ms, duration_ms; answers the babbler's node name; once its babble is
  over the babbler leaves the bus and `nodes` keeps its last row, marked retired, until a new babbler takes
  its name);
- `restart` (node): a bus-off node back on the bus;
- `trace`: start=true records every frame delivered from then on; then (since_ns: only frames ending after it)
  the frames as columns t_queued_ns, t_start_ns, t_end_ns (the model's times: queued at its node, start and end
  of frame), t_relay_ns (when the broker woke and handed it on), id, dlc, data (hex), node (the sender), with
  frames and lost (beyond the trace's capacity); stop=true ends the trace. A frame's wait for the bus is
  t_start_ns - t_queued_ns.

A refused request (unknown node or message, a bad argument, a fault on an instant bus) raises BusCtlError with
the broker's message, and changed nothing.
"""

from __future__ import annotations

import json
import socket

from hil.localwire import control_path


class BusCtlError(RuntimeError):
    """The broker refused the request, or there is no broker to ask."""


def request(channel: str, op: str, *, timeout_s: float = 5.0, **args) -> dict:
    """One request to the broker of `channel`; its answer without the "ok"."""
    path = control_path(channel)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
        except OSError as exc:
            raise BusCtlError(f"no local bus broker's control socket at {path} ({exc.strerror or exc})") from exc
        s.sendall(json.dumps({"op": op, **args}).encode() + b"\n")
        data = bytearray()   # a trace's answer runs to megabytes: no quadratic concatenation
        try:
            while not data.endswith(b"\n"):
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
        except OSError as exc:
            raise BusCtlError(f"the broker at {path} did not answer {op!r}: {exc}") from exc
    try:
        reply = json.loads(data)
    except json.JSONDecodeError as exc:
        raise BusCtlError(f"the broker at {path} answered {op!r} with {data[:200]!r}") from exc
    if not reply.pop("ok", False):
        raise BusCtlError(reply.get("error", "refused"))
    return reply


def info(channel: str) -> dict:
    return request(channel, "info")


def nodes(channel: str) -> list[dict]:
    return request(channel, "nodes")["nodes"]


def node(channel: str, name: str) -> dict:
    for row in nodes(channel):
        if row["name"] == name:
            return row
    raise BusCtlError(f"no node {name!r} on {channel}")


def stats(channel: str, window_ms: float = 1000.0) -> dict:
    return request(channel, "stats", window_ms=window_ms)


def fault(channel: str, kind: str, **args) -> dict:
    return request(channel, "fault", kind=kind, **{k: v for k, v in args.items() if v is not None})


def restart(channel: str, name: str) -> dict:
    return request(channel, "restart", node=name)


def trace(channel: str, *, start: bool = False, stop: bool = False, since_ns: int | None = None,
          timeout_s: float = 60.0) -> dict:
    """The broker's frame trace (op `trace`): start one, or read it (and stop it)."""
    args = {k: v for k, v in (("start", start), ("stop", stop), ("since_ns", since_ns)) if v}
    return request(channel, "trace", timeout_s=timeout_s, **args)
