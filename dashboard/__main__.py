"""``python -m dashboard``: the HIL web dashboard (viser), bound to 127.0.0.1 by default.

``--expose ADDR`` (or ``--host ADDR --allow-remote``) binds the web server on ADDR and adds ADDR to the Zenoh
listen endpoints; either needs the shared token (``HIL_TOKEN`` or ``--token-file``). With a token, a browser sees
everything but changes nothing (calibration, parameter files, run, recorder and replay control) until it has
entered the token (dashboard.auth)."""

from __future__ import annotations

import argparse
import logging
import sys


def _port(text: str) -> int:
    from hil.argtypes import port  # why: start-up time

    return port(text)


def build_parser() -> argparse.ArgumentParser:
    from plant_svc.core.manoeuvres import SCENARIOS  # why: start-up time

    ap = argparse.ArgumentParser(
        prog="python -m dashboard",
        description="HIL dashboard: 3D scene, live plots, status, run control and calibration over Zenoh.",
    )
    ap.add_argument("--host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1; anything else "
                    "needs --allow-remote)")
    ap.add_argument("--port", type=_port, default=8080, help="HTTP port (default 8080)")
    ap.add_argument("--allow-remote", action="store_true", help="allow a non-loopback --host or Zenoh endpoint "
                    "(needs the token, as --expose does)")
    from hil.security import add_exposure_arguments  # why: start-up time

    add_exposure_arguments(ap, what="the web server and the Zenoh listen port")
    ap.add_argument("--zenoh-config", default=None, help="JSON5 Zenoh config file replacing the port plan")
    ap.add_argument("--listen", action="append", default=None, help="Zenoh listen endpoint (repeatable)")
    ap.add_argument("--connect", action="append", default=None, help="Zenoh connect endpoint (repeatable)")
    ap.add_argument("--scenario", default="hdlc", choices=sorted(SCENARIOS), help="course drawn until the "
                    "plant reports one")
    ap.add_argument("--frame-hz", type=float, default=25.0, help="GUI push rate (default 25)")
    ap.add_argument("--window-s", type=float, default=10.0, help="plot window (default 10 s)")
    ap.add_argument("--fake-stack", action="store_true", help="also run the in-process fake plant/controller "
                    "(dashboard.devstack) for demos")
    ap.add_argument("--duration-s", type=float, default=None, help="exit after this long (default: until Ctrl-C)")
    ap.add_argument("--bus-channel", default="vcan0", metavar="NAME",
                    help="the local bus whose broker's measured load the Status tab shows, when it runs timed "
                         "(default vcan0, the bus `hil up` starts; '' for none: the services' worst-case figures)")
    return ap


STOP_STACKS_AFTER_S = 2.0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import ipaddress  # why: start-up time

    try:
        loopback = args.host == "localhost" or ipaddress.ip_address(args.host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not args.allow_remote:
        print(f"refusing to bind {args.host}: the dashboard is loopback-only unless --allow-remote", file=sys.stderr)
        return 2
    from hil.security import SecurityError, resolve_token, warn_exposed  # why: start-up time

    try:
        token = resolve_token(args)
        if args.expose is not None:
            if not loopback:
                raise SecurityError(f"--expose {args.expose} and --host {args.host}: give one of them")
            args.host = args.expose
        elif not loopback and token is None:
            raise SecurityError(f"--host {args.host}: binding beyond loopback needs a shared token; set HIL_TOKEN "
                                "or pass --token-file FILE (nothing was started)")
    except SecurityError as exc:
        print(f"dashboard: {exc}", file=sys.stderr)
        return 2
    from hil.proc import stop_on_signals  # why: start-up time

    stop = stop_on_signals()  # before logging, whose handler keeps the stream it finds
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")

    import viser  # why: start-up time

    from dashboard.app import Dashboard  # why: start-up time
    from hil.telemetry.session import SessionConfigError, beyond_loopback, build_config, open_config  # why: start-up

    try:
        cfg = build_config("dashboard", listen=args.listen, connect=args.connect, config_file=args.zenoh_config,
                           allow_non_loopback=args.allow_remote, expose=args.expose, extra_connect=args.zenoh_connect)
        session = open_config(cfg)
    except SessionConfigError as exc:
        print(f"zenoh: {exc}", file=sys.stderr)
        return 2
    exposed = [f"Zenoh {ep} (user/password authentication with the token)" for ep in beyond_loopback(cfg)]
    fake = None
    if args.fake_stack:
        from dashboard.devstack import FakeStack  # why: start-up time

        fake = FakeStack(session, scenario=args.scenario).start()
    server = viser.ViserServer(host=args.host, port=args.port, label="HIL 4WS-4WD", verbose=False)
    dash = Dashboard(server, session, frame_hz=args.frame_hz, window_s=args.window_s, scenario=args.scenario,
                     token=token, bus_channel=args.bus_channel or None).start()
    host = f"[{args.host}]" if ":" in args.host else args.host
    if not loopback or args.expose is not None:
        exposed.insert(0, f"dashboard http://{host}:{server.get_port()}/ (viewing open to all; changes need the "
                          "token)")
    warn_exposed("dashboard", exposed)
    print(f"dashboard on http://{host}:{server.get_port()}/" + (" (token required for changes)" if token else ""),
          flush=True)
    try:
        stop.wait(args.duration_s)
    finally:
        import faulthandler  # why: only at the stop

        # Should the stop hang, every thread's stack goes to stderr, where `hil up` shows it when it kills us.
        faulthandler.dump_traceback_later(STOP_STACKS_AFTER_S, file=sys.__stderr__)
        dash.close()
        if fake is not None:
            fake.close()
        server.stop()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
