"""`hil run --params-file`: a parameter file runs as the same values given by --param, differs from the
defaults, takes --param on top, and a bad file is refused in one line (exit 2) before anything runs."""

from __future__ import annotations

import json
import subprocess
import sys

from controller_svc.params.store import ParameterStore
from tests.conftest import ROOT

CHANGED = {"vehicle.mass_kg": 1900.0, "smc.reaching_gain_lambda_1ps": 14.0}


def _run(*args: str) -> tuple[int, dict | None, str]:
    proc = subprocess.run([sys.executable, "-m", "hil_cli", "run", "--in-process", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    out = proc.stdout.strip().splitlines()
    summary = json.loads(out[-1]) if proc.returncode in (0, 1) and out else None
    if summary:
        summary.pop("wall_s")
    return proc.returncode, summary, proc.stderr


def test_a_params_file_runs_as_its_values_given_by_param(tmp_path):
    store = ParameterStore()
    for name, value in CHANGED.items():
        store.stage(name, value)
    store.commit()
    path = tmp_path / "tuned.json"
    store.save_json(path)
    _, from_file, _ = _run("--params-file", str(path))
    _, from_param, _ = _run(*[a for n, v in CHANGED.items() for a in ("--param", f"{n}={v}")])
    _, default, _ = _run()
    assert from_file == from_param and from_file != default
    _, on_top, _ = _run("--params-file", str(path), "--param", "vehicle.mass_kg=1830")
    _, only_lambda, _ = _run("--param", "smc.reaching_gain_lambda_1ps=14")
    assert on_top == only_lambda, "--param overrides the file"


def test_a_bad_params_file_is_refused_in_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "hil4ws-controller-params", "format_version": 1, "parameters": '
                   '{"vehicle.mass_kg": -5}}')
    rc, _, err = _run("--params-file", str(bad))
    assert rc == 2 and "vehicle.mass_kg" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    rc, _, err = _run("--params-file", str(tmp_path / "missing.json"))
    assert rc == 2 and "Traceback" not in err
