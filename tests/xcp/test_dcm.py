"""`hil dcm export|import`: ASAM DCM 2.0 files round-trip every parameter exactly; a bad entry (unknown name,
value out of range, unsupported block) refuses the whole file with a clear message and changes nothing."""

import contextlib
import io
import math
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller_svc.params.store import ParameterStore
from controller_svc.xcp.core.dcm import DcmError, DcmValue, dcm_text, parse_dcm
from hil_cli.main import main

SPECS = ParameterStore.specs()


@dataclass
class Result:
    returncode: int
    stdout: str
    stderr: str


def hil(*args) -> Result:
    """`hil ARGS` in this process (the same entry point as the installed command), its exit code and output."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:   # argparse: --help and usage errors
            code = exc.code
    return Result(code, out.getvalue(), err.getvalue())


def value_of(spec):
    if spec.type == "int":
        return st.integers(math.ceil(spec.min), int(spec.max))
    return st.floats(spec.min, spec.max, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.fixed_dictionaries({s.name: value_of(s) for s in SPECS}))
def test_text_round_trip_is_exact_for_any_values_in_range(values):
    text = dcm_text(DcmValue(name=n, value=v, unit="u") for n, v in values.items())
    back = parse_dcm(text)
    assert back == values
    assert all(type(back[n]) is type(v) for n, v in values.items())


def test_parse_refuses_what_a_scalar_parameter_cannot_take_naming_the_line():
    ok = "KONSERVIERUNG_FORMAT 2.0\n\nFESTWERT a.b\n   WERT 1.5\nEND\n"
    assert parse_dcm("* comment\n" + ok) == {"a.b": 1.5}
    for bad, why in [
        ("FESTWERT a.b\n   WERT 1\nEND\n", "KONSERVIERUNG_FORMAT"),
        (ok + "KENNLINIE c.d 4\n", "line 6: KENNLINIE c.d"),
        (ok + "FESTWERT a.b\n   WERT 2\nEND\n", "line 6: a.b is given twice"),
        ("KONSERVIERUNG_FORMAT 2.0\nFESTWERT x\n   WERT abc\nEND\n", "line 3: FESTWERT x: WERT 'abc' is not a number"),
        ("KONSERVIERUNG_FORMAT 2.0\nFESTWERT x\n   TEXT \"on\"\nEND\n", "TEXT values are not supported"),
        ("KONSERVIERUNG_FORMAT 2.0\nFESTWERT x\n   WERT 1\n", "line 2: FESTWERT x has no END"),
        ("KONSERVIERUNG_FORMAT 1.0\n", "format '1.0' is not supported"),
    ]:
        with pytest.raises(DcmError, match=why.replace("(", r"\(").replace(")", r"\)")):
            parse_dcm(bad)


@pytest.fixture
def params_file(tmp_path):
    store = ParameterStore()
    store.stage_many({"smc.reaching_gain_lambda_1ps": 12.345678901234567, "allocation.ws_low_slope": 0.0041,
                      "allocation.osqp_max_iter": 333, "limits.front_steer_limit_rad": 0.4})
    store.commit()
    path = tmp_path / "params.json"
    store.save_json(path)
    return path


def test_export_then_import_gives_back_every_value_bit_for_bit(params_file, tmp_path):
    dcm = tmp_path / "set.dcm"
    assert hil("dcm", "export", "--params", params_file, "--out", dcm).returncode == 0
    text = dcm.read_text()
    assert text.count("FESTWERT ") == len(SPECS) and "WERT 12.345678901234567" in text and "WERT 333\n" in text
    target = tmp_path / "target.json"
    ParameterStore().save_json(target)
    proc = hil("dcm", "import", dcm, "--params", target)
    assert proc.returncode == 0, proc.stderr
    a, b = ParameterStore(), ParameterStore()
    a.load_json(params_file)
    b.load_json(target)
    a.commit(), b.commit()
    assert a.values() == b.values()
    assert {n: type(v) for n, v in a.values().items()} == {n: type(v) for n, v in b.values().items()}
    ref = tmp_path / "ref.dcm"
    assert hil("dcm", "export", "--params", params_file, "--page", "reference", "--out", ref).returncode == 0
    assert parse_dcm(ref.read_text()) == ParameterStore().values()


@pytest.mark.parametrize("edit, message", [
    (("FESTWERT smc.reaching_gain_lambda_1ps", "FESTWERT smc.no_such_gain"), "unknown parameter 'smc.no_such_gain'"),
    (("WERT 12.345678901234567", "WERT 150.0"), "smc.reaching_gain_lambda_1ps: 150.0 is out of range [0.0, 99.0] 1/s"),
    (("WERT 333\n", "WERT 33.5\n"), "allocation.osqp_max_iter: 33.5 is not an integer"),
    (("FESTWERT vehicle.mass_kg", "KENNLINIE vehicle.mass_kg 2"), "KENNLINIE vehicle.mass_kg"),
])
def test_a_bad_entry_refuses_the_file_and_changes_nothing(params_file, tmp_path, edit, message):
    dcm = tmp_path / "set.dcm"
    assert hil("dcm", "export", "--params", params_file, "--out", dcm).returncode == 0
    dcm.write_text(dcm.read_text().replace(*edit, 1))
    target = tmp_path / "target.json"
    ParameterStore().save_json(target)
    before = target.read_bytes()
    proc = hil("dcm", "import", dcm, "--params", target)
    assert proc.returncode == 2
    assert message in proc.stderr and "nothing changed" in proc.stderr, proc.stderr
    assert target.read_bytes() == before


def test_import_checks_cross_field_rules_too(tmp_path):
    dcm = tmp_path / "x.dcm"
    dcm.write_text(dcm_text([DcmValue(name="steering_ratio.transition_start_speed_mps", value=30.0)]))
    proc = hil("dcm", "import", dcm, "--params", tmp_path / "new.json")
    assert proc.returncode == 2 and "must be below" in proc.stderr and not (tmp_path / "new.json").exists()


def test_every_command_has_help():
    for args in (["a2l"], ["dcm"], ["dcm", "export"], ["dcm", "import"]):
        proc = hil(*args, "--help")
        assert proc.returncode == 0 and "usage: hil" in proc.stdout
