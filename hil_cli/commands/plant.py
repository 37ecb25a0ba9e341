"""`hil plant run | serve`: the plant emulator service (plant_svc.app)."""

from __future__ import annotations

HELP = "the plant emulator service"


def add_subparser(subparsers) -> None:
    from plant_svc import app  # why: start-up time (only this command's parser needs its options)

    plant = subparsers.add_parser("plant", help=HELP, description="The plant emulator service.")
    sub = plant.add_subparsers(dest="plant_command", required=True, metavar="SUBCOMMAND")
    p_run = sub.add_parser("run", help="run one manoeuvre as the plant on the bus",
                           description="Run the plant emulator on the bus for one manoeuvre (reset, run, report).")
    app.add_arguments(p_run)
    p_run.set_defaults(func=run)
    p_serve = sub.add_parser("serve", help="run the plant in real time with telemetry and run control",
                             description="Run the plant service in real time until stopped, publishing telemetry "
                                         "and taking run requests over Zenoh; each finished run prints one line "
                                         "(the text of its run_end event).")
    app.add_serve_arguments(p_serve)
    p_serve.set_defaults(func=serve)


def run(args) -> int:
    from plant_svc import app  # why: start-up time

    return app.run(args)


def serve(args) -> int:
    from plant_svc import app  # why: start-up time

    return app.serve(args)
