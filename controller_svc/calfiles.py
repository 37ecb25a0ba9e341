"""`hil a2l` and `hil dcm` (parsers in hil_cli.commands): the controller's A2L for an XCP tool, and its parameters as
ASAM DCM files.

* ``hil a2l [--out FILE] [--asap2-version 1.70|1.71]``: the ASAP2 description (1.70 by default) of exactly the
  memory map the controller's XCP slave serves (same parameter set, same EPK); the slave serves the same text
  by GET_ID type 4.
* ``hil dcm export [--params JSON | from the running controller] [--page working|reference] [--out FILE]``
* ``hil dcm import FILE.dcm [--params JSON | into the running controller]``: every name and value is checked
  first (unknown name, type, range, cross-field rules); one bad entry refuses the whole file and nothing
  changes. Into the running controller the values go over the calibration plane (Zenoh, the controller runs
  with ``--telemetry``) and apply together at its next cycle boundary.
"""

from __future__ import annotations

import sys
from pathlib import Path

from controller_svc.calibration import CalibrationClient, CalibrationError, CalibrationTimeout
from controller_svc.params.store import ParameterStore, write_text_atomic
from controller_svc.xcp.core.a2l import DEFAULT_ASAP2_VERSION
from controller_svc.xcp.core.dcm import DcmError, DcmValue, dcm_text, parse_dcm
from controller_svc.xcp.endpoint import DEFAULT_BUDGET_PCT, XcpOptions, controller_a2l
from hil.telemetry.session import open_session


class CliError(RuntimeError):
    """A command failed; the message says why (exit status 2)."""


def _write_text(path: str | None, text: str) -> None:
    if path in (None, "-"):
        sys.stdout.write(text)
        return
    write_text_atomic(path, text)


# --- hil a2l -------------------------------------------------------------------------------------------------
def a2l_for_controller(asap2_version: str = DEFAULT_ASAP2_VERSION) -> str:
    return controller_a2l(XcpOptions(budget_pct=DEFAULT_BUDGET_PCT), asap2_version)


def cmd_a2l(args) -> int:
    try:
        _write_text(args.out, a2l_for_controller(getattr(args, "asap2_version", DEFAULT_ASAP2_VERSION)))
    except OSError as exc:
        print(f"hil a2l: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if args.out not in (None, "-"):
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


# --- hil dcm -------------------------------------------------------------------------------------------------
def _store_from_file(path: str) -> ParameterStore:
    store = ParameterStore()
    store.load_json(path)
    result = store.commit()
    if result.error:
        raise CliError(result.error)
    return store


def _session(args):

    try:
        return open_session("dcm", config_file=args.zenoh_config)
    except Exception as exc:
        raise CliError(f"cannot open the Zenoh session: {exc}") from exc


def export_values(args) -> dict[str, float | int]:
    if args.params:
        return _store_from_file(args.params).values(args.page)

    session = _session(args)
    try:
        return dict(CalibrationClient(session, timeout_s=args.timeout, source="dcm").get_many(page=args.page).values)
    except (CalibrationError, CalibrationTimeout) as exc:
        raise CliError(f"the controller did not answer ({exc}); is it running with --telemetry?") from exc
    finally:
        session.close()


def cmd_dcm_export(args) -> int:
    try:
        values = export_values(args)
    except (CliError, ValueError) as exc:
        print(f"hil dcm export: {exc}", file=sys.stderr)
        return 2
    specs = ParameterStore.specs()
    text = dcm_text((DcmValue(name=s.name, value=values[s.name], unit=s.unit, description=s.description)
                     for s in specs if s.name in values),
                    header=f"hil4ws controller parameters, {args.page} page, written by hil dcm export")
    try:
        _write_text(args.out, text)
    except OSError as exc:
        print(f"hil dcm export: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


def check_import(values: dict[str, float | int], base: ParameterStore | None = None) -> ParameterStore:
    """A store holding ``base``'s values with ``values`` committed, or ParameterError (names, ranges, rules)."""
    store = ParameterStore()
    if base is not None:
        store.stage_many(base.values(), source="dcm", op="load")
        store.commit()
    store.stage_many(values, source="dcm", op="load")
    result = store.commit()
    if result.error:
        raise ValueError(result.error)
    return store


def cmd_dcm_import(args) -> int:
    try:
        values = parse_dcm(Path(args.file).read_text(encoding="utf-8"))
    except OSError as exc:
        print(f"hil dcm import: cannot read {args.file}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except UnicodeDecodeError:
        print(f"hil dcm import: {args.file} is not a DCM text file; nothing changed", file=sys.stderr)
        return 2
    except DcmError as exc:
        print(f"hil dcm import: {args.file}: {exc}; nothing changed", file=sys.stderr)
        return 2
    try:
        if args.params:
            base = _store_from_file(args.params) if Path(args.params).exists() else None
            store = check_import(values, base)
            if not args.dry_run:
                store.save_json(args.params)
        else:
            check_import(values)   # names and ranges before anything reaches the controller
            if not args.dry_run:
                _import_live(args, values)
    except (CliError, ValueError) as exc:
        print(f"hil dcm import: {args.file}: {exc}; nothing changed", file=sys.stderr)
        return 2
    what = "checked" if args.dry_run else "imported"
    print(f"{what} {len(values)} parameters from {args.file}", file=sys.stderr)
    return 0


def _import_live(args, values: dict[str, float | int]) -> None:

    session = _session(args)
    try:
        CalibrationClient(session, timeout_s=args.timeout, source="dcm").set_many(values)
    except CalibrationError as exc:
        raise CliError(f"the controller refused it: {exc}") from exc
    except CalibrationTimeout as exc:
        raise CliError(f"the controller did not answer ({exc}); is it running with --telemetry?") from exc
    finally:
        session.close()
