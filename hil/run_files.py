"""The files a service leaves in its `--out` directory: `<role>_log.npz` and `<role>_summary.json`.

One place for the names, so the services that write them and the evaluation that reads them agree.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_run_files(directory: str | Path, role: str, log: dict[str, np.ndarray], summary: dict) -> None:
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / f"{role}_log.npz", **log)
    (out / f"{role}_summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def read_run_log(directory: str | Path, role: str) -> dict[str, np.ndarray]:
    with np.load(Path(directory) / f"{role}_log.npz") as f:
        return {k: f[k] for k in f.files}


def read_run_summary(directory: str | Path, role: str) -> dict:
    return json.loads((Path(directory) / f"{role}_summary.json").read_text())
