"""`hil export`: a recording's frames or signals in other formats (hil.recording.export)."""

from __future__ import annotations

from hil_cli.commands import delegate

HELP = "export a recording: candump, asc, blf, csv, parquet, mf4"


def add_subparser(subparsers) -> None:
    delegate(subparsers, "export", "hil.recording.export", help=HELP,
             description="Export a recording's raw frames through python-can's writers "
                         "(candump -L, ASC, BLF), its decoded signals as a table (CSV, "
                         "Parquet; one column per signal, time in s), or both and the calibration log "
                         "as ASAM MDF 4 (MF4: one channel group per DBC message).")
