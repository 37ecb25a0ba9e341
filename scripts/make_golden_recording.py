"""Regenerate the golden replay data: tests/data/golden_session.mcap.

A short lockstep session (ISO 3888-1 at 80 km/h, mu 0.85, proposed, seed 0; the first 2 s) recorded as the
recorder records the stack (`evaluation.session_sim`), with one calibration change through the store at
cycle 100 (SMC reaching gain lambda 10 -> 14 1/s, source "dashboard"). Virtual time and fixed metadata make
the file depend only on the code: rerun this script after a deliberate change of the plant, the controller
or the recording format, and commit the new file with the change.

    .venv/bin/python scripts/make_golden_recording.py [--out tests/data/golden_session.mcap]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.runner import RunConfig  # noqa: E402
from evaluation.session_sim import CalibrationStep, record_in_process  # noqa: E402

CONFIG = RunConfig(manoeuvre="hdlc", speed_kmh=80.0, mu=0.85, strategy="proposed", seed=0)
CYCLES = 200
CHANGES = (CalibrationStep(cycle=100, name="smc.reaching_gain_lambda_1ps", value=14.0, source="dashboard"),)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "tests" / "data" / "golden_session.mcap"), help="output file")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path, result = record_in_process(CONFIG, tmp, changes=CHANGES, max_cycles=CYCLES, prefix="golden",
                                         metadata={"operator_comment": "golden replay data "
                                                   "(scripts/make_golden_recording.py)"})
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, out)
    print(f"{out}: {out.stat().st_size} bytes, {result.cycles + 1} cycles, {len(CHANGES)} calibration change(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
