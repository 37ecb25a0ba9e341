"""`hil export`: a recording's raw frames through python-can's writers, its decoded signals as tables."""

from __future__ import annotations

FORMATS = ("candump", "asc", "blf", "csv", "parquet", "mf4")


def add_arguments(parser) -> None:
    parser.add_argument("file", help="MCAP recording")
    parser.add_argument("--format", required=True, choices=FORMATS, help="output format")
    parser.add_argument("-o", "--output", help="output file (default: FILE with the format's extension)")


def run(args) -> int:
    raise NotImplementedError("hil export: being built")
