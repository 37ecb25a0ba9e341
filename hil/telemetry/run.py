"""Run control over ``hil/plant/run``: the request check the plant applies, and a small client.

The plant serves the queryable (``rpc.Server(session, RUN, handler)``); ``check_run_request`` is the
validation it (and the fake stack) applies before accepting: a known scenario name, entry speed in
(0, 80] m/s (DBC v_x range), mu in [0.05, 1.2] (hil.core.types.MU_MIN/MU_MAX, the plant's range), a known strategy.
"""

from __future__ import annotations

import math
import time

import zenoh

from hil.core.types import MU_MAX, MU_MIN, Strategy
from hil.telemetry import payloads as p
from hil.telemetry import rpc
from hil.telemetry.topics import RUN


def check_run_request(req: p.RunRequest, scenario_names: frozenset[str] | set[str]) -> str | None:
    """None if the request may be accepted, else the reason it is refused."""
    if req.action is p.RunAction.START:
        if req.manoeuvre not in scenario_names:
            return f"unknown manoeuvre {req.manoeuvre!r}; known: {sorted(scenario_names)}"
    elif req.manoeuvre and req.manoeuvre not in scenario_names:
        return f"unknown manoeuvre {req.manoeuvre!r}; known: {sorted(scenario_names)}"
    if req.speed_mps is not None and not (math.isfinite(req.speed_mps) and 0.0 < req.speed_mps <= 80.0):
        return f"speed {req.speed_mps!r} m/s out of range (0, 80]"
    if req.mu is not None and not (math.isfinite(req.mu) and MU_MIN <= req.mu <= MU_MAX):
        return f"mu {req.mu!r} out of range [{MU_MIN:g}, {MU_MAX:g}]"
    if req.strategy is not None and req.strategy not in tuple(Strategy):
        return f"unknown strategy {req.strategy!r}"
    return None


class RunClient:
    """Start, stop or reset a run; raises rpc.RemoteError / rpc.RequestTimeout, returns the RunReply
    (which may be ``accepted=False`` with a reason)."""

    def __init__(self, session: zenoh.Session, *, timeout_s: float = 2.0) -> None:
        self._session = session
        self.timeout_s = timeout_s

    def request(self, action: p.RunAction, *, manoeuvre: str = "", speed_mps: float | None = None,
                mu: float | None = None, strategy: Strategy | None = None, mirrored: bool = False) -> p.RunReply:
        req = p.RunRequest(timestamp_ns=time.monotonic_ns(), action=action, manoeuvre=manoeuvre, speed_mps=speed_mps,
                           mu=mu, strategy=strategy, mirrored=mirrored)
        return rpc.call(self._session, RUN, req, timeout_s=self.timeout_s)

    def start(self, manoeuvre: str, **kw) -> p.RunReply:
        return self.request(p.RunAction.START, manoeuvre=manoeuvre, **kw)

    def stop(self) -> p.RunReply:
        return self.request(p.RunAction.STOP)

    def reset(self, manoeuvre: str = "") -> p.RunReply:
        return self.request(p.RunAction.RESET, manoeuvre=manoeuvre)
