"""`hil a2l`: the controller's A2L for an XCP tool (controller_svc.calfiles)."""

from __future__ import annotations

HELP = "write the controller's A2L (ASAP2 1.70, or 1.71) for an XCP tool"


def add_subparser(subparsers) -> None:
    from hil import argtypes  # why: start-up time (only this command's parser needs it)

    parser = subparsers.add_parser("a2l", help=HELP,
                                   description="Write the A2L of the controller's XCP slave: every parameter as a "
                                               "CHARACTERISTIC with its limits, every internal signal as a "
                                               "MEASUREMENT, XCP on CAN 0x7E0/0x7E1 at 500 kbit/s, EPK included.")
    parser.add_argument("--out", metavar="FILE", type=argtypes.output_path,
                        help="write here (default: standard output)")
    # The versions by name, not from controller_svc: its import costs this parser's start-up.
    parser.add_argument("--asap2-version", choices=("1.70", "1.71"), default="1.70",
                        help="the file's ASAP2 version (default 1.70: CANape 14 does not load 1.71)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from controller_svc import calfiles as cli  # why: start-up time

    return cli.cmd_a2l(args)
