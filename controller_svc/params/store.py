"""Parameter store: every tunable of ``controller_svc.core.config`` with name, unit, range, step and index.

* Names are ``"<block>.<field>"`` (e.g. ``"smc.reaching_gain_lambda_1ps"``); ``index`` is the stable position
  in ``parameter_specs()`` (blocks in ``BLOCK_TYPES`` order, fields in declaration order). XCP maps indices
  to addresses, so new parameters are appended at the end of their block's dataclass, never inserted.
* Writes are staged (``stage``) from any thread and validated at once (unknown name, wrong type, out of
  range -> ``ParameterError`` naming parameter, value, range and unit). The controller calls ``commit()`` at
  the start of a cycle: all staged values are applied together or, if any block then fails its
  cross-field checks, none is (the staged set is discarded and the result says why). Each commit that changes a
  value bumps ``version`` (16 bits, wraps 65535 -> 0), which CTRL_STATUS.ParamVersion reports; a commit whose
  staged values all equal the working ones changes nothing and keeps the version (``applied`` False, no error).
* Values: Python or numpy real numbers (numpy integer and floating scalars are taken and stored as Python
  int/float); bools, non-numbers, non-finite values and ints too large for a float raise ``ParameterError``.
* ``snapshot()`` returns the immutable ``ControllerParams`` of the current version: one consistent set per cycle.
* Working page (what the controller uses) and reference page: ``copy_working_to_reference``,
  ``copy_reference_to_working`` and ``revert`` (staged, applied by the next commit), ``diff``.
* ``save_json`` / ``load_json``: load validates the whole file first; a bad file changes nothing.
* Pending staged writes are never dropped silently: ``copy_reference_to_working`` and a working-page
  ``load_json`` replace the whole staged set, so with writes pending they raise ``ParameterError`` naming them
  (as CANape warns before a page copy over unsaved changes) unless ``discard_pending=True`` says to drop them.
All public methods take the store's lock.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from controller_svc.core.config import (
    BLOCK_TYPES,
    ControllerParams,
    ParamBlock,
    ParameterError,
    check_value,
)

FILE_FORMAT = "hil4ws-controller-params"
FILE_FORMAT_VERSION = 1
PAGES = ("working", "reference")


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same directory: a reader sees the old file or
    the new one, never half of it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass(frozen=True, kw_only=True, slots=True)
class ParameterSpec:
    index: int
    name: str
    block: str
    field: str
    type: str
    unit: str
    default: float | int
    min: float
    max: float
    step: float
    description: str


@dataclass(frozen=True, kw_only=True, slots=True)
class ParamChange:
    """One applied change of the working page, for the calibration log."""

    name: str
    old: float | int
    new: float | int
    source: str  # who asked: dashboard, file, cli, xcp, ...
    op: str      # how: set, load, revert, copy_reference_to_working, startup


@dataclass(frozen=True, kw_only=True, slots=True)
class CommitResult:
    applied: bool
    version: int
    changed: tuple[str, ...]
    error: str | None = None
    changes: tuple[ParamChange, ...] = ()


def _build_specs() -> tuple[ParameterSpec, ...]:
    out = []
    for cls in BLOCK_TYPES:
        for f in fields(cls):
            md = f.metadata
            out.append(
                ParameterSpec(
                    index=len(out), name=f"{cls.BLOCK}.{f.name}", block=cls.BLOCK, field=f.name,
                    type="int" if f.type in (int, "int") else "float", unit=md["unit"], default=f.default,
                    min=md["min"], max=md["max"], step=md["step"], description=md["description"],
                )
            )
    return tuple(out)


_SPECS = _build_specs()
_BY_NAME = {s.name: s for s in _SPECS}
_BLOCK_BY_NAME = {cls.BLOCK: cls for cls in BLOCK_TYPES}
# ControllerParams attribute holding each block, e.g. "smc" -> "smc".
_ATTR_BY_BLOCK = {type(f.default_factory()).BLOCK: f.name for f in fields(ControllerParams)}


def parameter_specs() -> tuple[ParameterSpec, ...]:
    """All parameters in their stable index order."""
    return _SPECS


def _validate(name: str, value: Any) -> float | int:
    spec = _BY_NAME.get(name)
    if spec is None:
        raise ParameterError(f"unknown parameter {name!r}")
    check_value(spec.block, spec.field, spec.type, {"unit": spec.unit, "min": spec.min, "max": spec.max}, value)
    return int(value) if spec.type == "int" else float(value)


def _params_from_values(values: dict[str, float | int]) -> ControllerParams:
    blocks: dict[str, ParamBlock] = {}
    for block, cls in _BLOCK_BY_NAME.items():
        kwargs = {f.name: values[f"{block}.{f.name}"] for f in fields(cls)}
        blocks[_ATTR_BY_BLOCK[block]] = cls(**kwargs)
    return ControllerParams.from_blocks(blocks)


def _values_from_params(params: ControllerParams) -> dict[str, float | int]:
    out: dict[str, float | int] = {}
    for block in (getattr(params, a) for a in _ATTR_BY_BLOCK.values()):
        for f in fields(block):
            out[f"{block.BLOCK}.{f.name}"] = getattr(block, f.name)
    return out


def write_params_file(path: str | Path, values: dict[str, float | int], *, page: str, version: int) -> None:
    """A parameter file (what ``load_json`` reads): every parameter of ``values`` in index order."""
    doc = {
        "format": FILE_FORMAT, "format_version": FILE_FORMAT_VERSION, "page": page,
        "param_version": version, "parameters": {s.name: values[s.name] for s in _SPECS},
    }
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")


class ParameterStore:
    """Thread-safe calibration store; the controller thread commits and snapshots once per cycle."""

    def __init__(self, params: ControllerParams | None = None) -> None:
        self._lock = threading.RLock()
        p = params if params is not None else ControllerParams()
        self._working = _values_from_params(p)
        self._reference = dict(self._working)
        self._staged: dict[str, float | int] = {}
        self._sources: dict[str, tuple[str, str]] = {}  # (source, op) of each pending write: the calibration log
        self._snapshot = p
        self._version = 0
        self._idle: CommitResult | None = None

    # --- introspection -------------------------------------------------------------------------
    @staticmethod
    def specs() -> tuple[ParameterSpec, ...]:
        return _SPECS

    @staticmethod
    def spec(name_or_index: str | int) -> ParameterSpec:
        if isinstance(name_or_index, int):
            if not 0 <= name_or_index < len(_SPECS):
                raise ParameterError(f"no parameter with index {name_or_index}")
            return _SPECS[name_or_index]
        try:
            return _BY_NAME[name_or_index]
        except KeyError:
            raise ParameterError(f"unknown parameter {name_or_index!r}") from None

    @property
    def version(self) -> int:
        with self._lock:
            return self._version

    def get(self, name: str, page: str = "working") -> float | int:
        self.spec(name)
        with self._lock:
            return self._page(page)[name]

    def values(self, page: str = "working") -> dict[str, float | int]:
        with self._lock:
            return dict(self._page(page))

    def staged(self) -> dict[str, float | int]:
        with self._lock:
            return dict(self._staged)

    def snapshot(self) -> ControllerParams:
        """The committed parameter set (immutable) of the current version."""
        with self._lock:
            return self._snapshot

    def block(self, cls: type[ParamBlock]) -> ParamBlock:
        with self._lock:
            return getattr(self._snapshot, _ATTR_BY_BLOCK[cls.BLOCK])

    # --- writes --------------------------------------------------------------------------------
    def stage(self, name: str, value: Any, *, source: str = "", op: str = "set") -> None:
        """Validate and stage one write; applied by the next ``commit``. ``source`` (dashboard, file, xcp, ...)
        and ``op`` travel with the change into the calibration log."""
        v = _validate(name, value)
        with self._lock:
            self._staged[name] = v
            self._sources[name] = (source, op)

    # --- XCP: whole-set validation for a calibration tool's writes and page copies ------------
    def stage_many(self, values: dict[str, Any], *, source: str = "", op: str = "set") -> None:
        """Validate ``values`` together and stage all of them, or raise ``ParameterError`` and stage none.

        Each value is checked (name, type, range) and then every block is built from the working page with the
        staged and the new values, so a cross-field rule is refused here rather than at the next commit."""
        checked = {name: _validate(name, value) for name, value in values.items()}
        with self._lock:
            candidate = dict(self._working)
            candidate.update(self._staged)
            candidate.update(checked)
            # Only the blocks the candidate changes are rebuilt (a calibration tool writes one value at a time
            # between cycles); the others are the committed ones, and from_blocks sees the whole set.
            touched = {_BY_NAME[n].block for n in (*self._staged, *checked)}
            blocks = {attr: getattr(self._snapshot, attr) for attr in _ATTR_BY_BLOCK.values()}
            for block in touched:
                cls = _BLOCK_BY_NAME[block]
                blocks[_ATTR_BY_BLOCK[block]] = cls(**{f.name: candidate[f"{block}.{f.name}"] for f in fields(cls)})
            ControllerParams.from_blocks(blocks)
            self._staged.update(checked)
            self._sources.update(dict.fromkeys(checked, (source, op)))

    @staticmethod
    def check_values(values: dict[str, Any]) -> dict[str, float | int]:
        """Each value checked alone (name, type, range; no cross-field rule), converted to its type; raises
        ``ParameterError`` at the first that fails."""
        return {name: _validate(name, value) for name, value in values.items()}

    @staticmethod
    def check_page(values: dict[str, Any]) -> None:
        """Raise ``ParameterError`` unless ``values`` (every parameter) is a valid, consistent page."""
        _params_from_values({name: _validate(name, value) for name, value in values.items()})

    def set_reference_values(self, values: dict[str, Any]) -> dict[str, tuple[float | int, float | int]]:
        """Validate a whole page and make it the reference page (all or nothing; the working page is untouched).
        Returns name -> (old, new) of the reference values that changed."""
        checked = {name: _validate(name, value) for name, value in values.items()}
        with self._lock:
            candidate = dict(self._reference)
            candidate.update(checked)
            _params_from_values(candidate)
            changed = {n: (self._reference[n], v) for n, v in candidate.items() if self._reference[n] != v}
            self._reference = candidate
            return changed
    # --- end XCP additions -------------------------------------------------------------------------------

    def discard_staged(self) -> None:
        with self._lock:
            self._staged.clear()
            self._sources.clear()

    def commit(self) -> CommitResult:
        """Apply every staged write together, or none of them. Called at a cycle boundary."""
        with self._lock:
            if not self._staged:  # every cycle but a calibration's: one shared result per version
                idle = self._idle
                if idle is None or idle.version != self._version:
                    idle = self._idle = CommitResult(applied=False, version=self._version, changed=())
                return idle
            staged, self._staged = self._staged, {}
            sources, self._sources = self._sources, {}
            candidate = dict(self._working)
            candidate.update(staged)
            changed = tuple(n for n in staged if self._working[n] != candidate[n])
            if not changed:  # every staged value is the working one: nothing to apply, the version stays
                return CommitResult(applied=False, version=self._version, changed=())
            try:
                params = _params_from_values(candidate)
            except ParameterError as exc:
                return CommitResult(applied=False, version=self._version, changed=(), error=str(exc))
            changes = tuple(ParamChange(name=n, old=self._working[n], new=candidate[n],
                                        source=sources.get(n, ("", "set"))[0], op=sources.get(n, ("", "set"))[1])
                            for n in changed)
            self._working = candidate
            self._snapshot = params
            self._version = (self._version + 1) & 0xFFFF
            return CommitResult(applied=True, version=self._version, changed=changed, changes=changes)

    # --- pages ---------------------------------------------------------------------------------
    def _page(self, page: str) -> dict[str, float | int]:
        if page == "working":
            return self._working
        if page == "reference":
            return self._reference
        raise ValueError(f"unknown page {page!r}; pages are {PAGES}")

    def copy_working_to_reference(self) -> dict[str, tuple[float | int, float | int]]:
        """Copy the working page onto the reference page; returns name -> (old, new) reference values."""
        with self._lock:
            changed = {n: (r, self._working[n]) for n, r in self._reference.items() if r != self._working[n]}
            self._reference = dict(self._working)
            return changed

    def _refuse_pending(self, what: str, discard_pending: bool) -> None:
        """Raise unless nothing is staged or the caller said to discard it (the lock is held)."""
        if self._staged and not discard_pending:
            names = sorted(self._staged)
            shown = ", ".join(names[:5]) + (f", ... ({len(names)} in all)" if len(names) > 5 else "")
            raise ParameterError(f"{what} would discard {len(names)} pending staged write(s) ({shown}); commit "
                                 "or discard them first, or pass discard_pending=True")

    def copy_reference_to_working(self, *, source: str = "", discard_pending: bool = False) -> None:
        """Stage the whole reference page onto the working page (applied by the next commit).

        Refused (``ParameterError``) while other writes are pending, unless ``discard_pending``."""
        with self._lock:
            self._refuse_pending("copy_reference_to_working", discard_pending)
            self._staged = dict(self._reference)
            self._sources = dict.fromkeys(self._staged, (source, "copy_reference_to_working"))

    def revert(self, name: str, *, source: str = "") -> None:
        """Stage the reference value of one parameter."""
        self.spec(name)
        with self._lock:
            self._staged[name] = self._reference[name]
            self._sources[name] = (source, "revert")

    def diff(self) -> dict[str, tuple[float | int, float | int]]:
        """Parameters whose working value differs from the reference: name -> (working, reference)."""
        with self._lock:
            return {n: (w, self._reference[n]) for n, w in self._working.items() if w != self._reference[n]}

    # --- files ---------------------------------------------------------------------------------
    def save_json(self, path: str | Path, page: str = "working") -> None:
        with self._lock:
            values = dict(self._page(page))
            version = self._version
        write_params_file(path, values, page=page, version=version)

    def load_json(self, path: str | Path, page: str = "working", *, source: str = "file",
                  discard_pending: bool = False) -> int:
        """Load a file into a page after validating all of it; working-page values are staged (replacing the
        staged set: refused with ``ParameterError`` while writes are pending, unless ``discard_pending``).

        Returns the number of parameters in the file. Raises ParameterError (nothing changed) on any
        problem: unreadable JSON, wrong format, unknown names, bad types or ranges, inconsistent blocks.
        """
        self._page(page)
        try:
            doc = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ParameterError(f"cannot read parameter file {path}: {exc}") from exc
        if not isinstance(doc, dict) or doc.get("format") != FILE_FORMAT:
            raise ParameterError(f"{path}: not a {FILE_FORMAT} file")
        params = doc.get("parameters")
        if not isinstance(params, dict):
            raise ParameterError(f"{path}: 'parameters' must be an object")
        values = {name: _validate(name, value) for name, value in params.items()}
        with self._lock:
            if page == "working":
                self._refuse_pending(f"loading {path} into the working page", discard_pending)
            base = dict(self._page(page))
            base.update(values)
            _params_from_values(base)
            if page == "working":
                self._staged = values
                self._sources = dict.fromkeys(values, (source, "load"))
            else:
                self._reference = base
        return len(values)


def overrides_from_file(path: str | Path) -> tuple[tuple[str, float | int], ...]:
    """The parameters of a store file that differ from the defaults, sorted by name, as run overrides
    (`RunConfig.controller_params`); raises ``ParameterError`` for a file the store refuses."""
    store = ParameterStore()
    store.load_json(path)
    result = store.commit()
    if result.error:
        raise ParameterError(f"{path}: {result.error}")
    defaults = ParameterStore().values()
    return tuple(sorted((n, v) for n, v in store.values().items() if v != defaults[n]))

