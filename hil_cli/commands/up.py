"""`hil up`: the whole stack and the main job (hil_cli.stack)."""

from __future__ import annotations

from hil_cli.commands import delegate

HELP = "start the whole stack and run the main job"


def add_subparser(subparsers) -> None:
    delegate(subparsers, "up", "hil_cli.stack", help=HELP,
             description="Start the bus (vcan0 if present, else the local bus), the "
                         "controller, the plant and the dashboard, and run the default HDLC "
                         "(90 km/h, mu 0.85, proposed) at once and in a loop. After the start-up "
                         "lines, each finished run prints one line (the text of the plant's run_end "
                         "event): run number, manoeuvre, entry speed, mu, strategy and parameter "
                         "version, passed or why it failed, cones struck, peak |beta| and |a_y|; "
                         "--quiet leaves them out. Ctrl-C stops everything.")
