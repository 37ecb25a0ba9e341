"""The operator's side of tests/test_multihost.py, run inside the plant's network namespace (``ip netns exec``).

It joins Zenoh with the token: the plant over loopback, the controller over the veth pair (the other namespace).
Handshake: the controller's calibration plane answers ``list`` across the veth. Then it starts one HDLC run with
the plant's run control (the plant relays the strategy to the controller across the veth), applies one
calibration change while the car drives (the reply comes after a controller cycle-boundary commit, so the
controller is cycling on the hub's frames), and waits for the plant's ``run_end`` event. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LAMBDA = "smc.reaching_gain_lambda_1ps"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plant", required=True, help="plant's Zenoh endpoint (loopback, this namespace)")
    ap.add_argument("--controller", required=True, help="controller's Zenoh endpoint (across the veth)")
    ap.add_argument("--speed-kmh", type=float, default=80.0)
    ap.add_argument("--timeout-s", type=float, default=90.0)
    args = ap.parse_args()

    from controller_svc.calibration import CalibrationClient, CalibrationError, CalibrationTimeout
    from hil.core.types import Strategy
    from hil.telemetry import payloads as p
    from hil.telemetry.publisher import TelemetrySubscriber
    from hil.telemetry.run import RunClient
    from hil.telemetry.session import open_session
    from hil.telemetry.topics import CONTROLLER_STATE, EVENTS

    out: dict = {"errors": []}
    session = open_session("observer", listen=[], connect=[args.plant, args.controller], allow_non_loopback=True)
    try:
        events = TelemetrySubscriber(session, EVENTS, service="plant")
        ctrl_state = TelemetrySubscriber(session, CONTROLLER_STATE, capacity=100_000)
        calib = CalibrationClient(session, timeout_s=2.0, source="multihost-test")
        deadline = time.monotonic() + 30
        listing = None
        while listing is None:
            try:
                listing = calib.list()
            except (CalibrationError, CalibrationTimeout) as exc:
                if time.monotonic() > deadline:
                    out["errors"].append(f"calibration plane across the veth never answered: {exc}")
                    print(json.dumps(out), flush=True)
                    return 1
        out["params_listed"] = len(listing.params)
        before = next(i.working for i in listing.params if i.name == LAMBDA)
        reply = None
        deadline = time.monotonic() + 20
        while reply is None or not reply.accepted:
            reply = RunClient(session, timeout_s=5.0).start("hdlc", speed_mps=args.speed_kmh / 3.6, mu=0.85,
                                                            strategy=Strategy.PROPOSED)
            if not reply.accepted and time.monotonic() > deadline:
                out["errors"].append(f"run start refused: {reply.reason}")
                break
        out["run_accepted"] = bool(reply.accepted)
        out["run_id"] = reply.run_id
        new = round(before * 1.1, 6)
        try:
            applied = calib.set(LAMBDA, new)
            out["calib_applied"] = {"name": LAMBDA, "before": before, "after": applied.applied[LAMBDA],
                                    "version": applied.version}
        except (CalibrationError, CalibrationTimeout) as exc:
            out["errors"].append(f"calibration set across the veth failed: {exc}")
        end = None
        deadline = time.monotonic() + args.timeout_s
        while end is None and time.monotonic() < deadline:
            for r in events.drain():
                ev: p.Event = r.payload
                if ev.code == "run_end":
                    end = ev.message
            time.sleep(0.05)
        out["run_end"] = end
        if end is None:
            out["errors"].append(f"no run_end event within {args.timeout_s:g} s")
        ctrl = ctrl_state.drain()
        out["controller_states"] = len(ctrl)
        out["controller_cycles_seen"] = max((r.payload.cycle for r in ctrl), default=None)
        events.close()
        ctrl_state.close()
    finally:
        session.close()
    print(json.dumps(out), flush=True)
    return 0 if not out["errors"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
