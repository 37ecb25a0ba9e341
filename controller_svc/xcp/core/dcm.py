"""ASAM DCM 2.0 parameter files (the "Dateiformat für Calibration Map" INCA and CANape read and write).

The controller's parameters are all scalars, so a file holds one ``FESTWERT`` block per parameter::

    KONSERVIERUNG_FORMAT 2.0

    FESTWERT smc.reaching_gain_lambda_1ps
       LANGNAME "lambda, eq. (31)"
       EINHEIT_W "1/s"
       WERT 10.0
    END

Values are written as Python's shortest round-trip decimals, so export then import gives back every value
bit for bit. ``parse_dcm`` accepts comment lines (``*`` or ``!``), ``FUNKTIONEN`` blocks and the optional
``FUNKTION``/``DISPLAYNAME`` lines, and refuses what a scalar parameter cannot take (curves, maps, arrays,
texts) with the line number, so an import either applies a whole file or nothing.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

DCM_FORMAT = "2.0"
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_ARRAY_BLOCKS = ("FESTWERTEBLOCK", "KENNLINIE", "KENNFELD", "GRUPPENKENNLINIE", "GRUPPENKENNFELD",
                 "FESTKENNLINIE", "FESTKENNFELD", "STUETZSTELLENVERTEILUNG", "TEXTSTRING")


class DcmError(ValueError):
    """A DCM file cannot be read; the message names the line."""


@dataclass(frozen=True, kw_only=True, slots=True)
class DcmValue:
    name: str
    value: float | int
    unit: str = ""
    description: str = ""


def _quote(text: str) -> str:
    return '"' + text.replace('"', "'").replace("\n", " ") + '"'


def format_value(value: float | int) -> str:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{value!r} is not a number")
    if isinstance(value, int):
        return str(value)
    if not math.isfinite(value):
        raise ValueError(f"{value!r} cannot be written to a DCM file")
    return repr(float(value))


def dcm_text(values: Iterable[DcmValue], *, header: str = "") -> str:
    lines = []
    for line in header.splitlines():
        lines.append(f"* {line}".rstrip())
    lines += [f"KONSERVIERUNG_FORMAT {DCM_FORMAT}", ""]
    for v in values:
        lines.append(f"FESTWERT {v.name}")
        if v.description:
            lines.append(f"   LANGNAME {_quote(v.description)}")
        lines.append(f"   EINHEIT_W {_quote(v.unit)}")
        lines.append(f"   WERT {format_value(v.value)}")
        lines.append("END")
        lines.append("")
    return "\n".join(lines)


def parse_dcm(text: str) -> dict[str, float | int]:
    """name -> value of every FESTWERT in ``text`` (ints stay ints). Raises DcmError naming the line."""
    values: dict[str, float | int] = {}
    block: str | None = None        # name of the FESTWERT being read
    value: float | int | None = None
    start = 0
    seen_format = False
    in_functions = False
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(("*", "!")):
            continue
        keyword, _, rest = line.partition(" ")
        rest = rest.strip()
        if in_functions:
            if keyword == "END":
                in_functions = False
            continue
        if block is None:
            if keyword == "KONSERVIERUNG_FORMAT":
                if rest != DCM_FORMAT:
                    raise DcmError(f"line {number}: DCM format {rest!r} is not supported (only {DCM_FORMAT})")
                seen_format = True
            elif keyword == "FUNKTIONEN":
                in_functions = True
            elif keyword == "FESTWERT":
                if not rest or " " in rest:
                    raise DcmError(f"line {number}: FESTWERT wants one parameter name, got {rest!r}")
                if rest in values:
                    raise DcmError(f"line {number}: {rest} is given twice")
                block, value, start = rest, None, number
            elif keyword in _ARRAY_BLOCKS:
                raise DcmError(f"line {number}: {keyword} {rest.split(' ')[0]}: the controller's parameters are "
                               "scalars (FESTWERT only)")
            else:
                raise DcmError(f"line {number}: unexpected {keyword!r} outside a block")
            continue
        if keyword == "END":
            if value is None:
                raise DcmError(f"line {start}: FESTWERT {block} has no WERT")
            values[block] = value
            block = None
        elif keyword == "WERT":
            if value is not None:
                raise DcmError(f"line {number}: FESTWERT {block} has two WERT lines")
            if not _NUMBER.match(rest):
                raise DcmError(f"line {number}: FESTWERT {block}: WERT {rest!r} is not a number")
            value = int(rest) if re.fullmatch(r"[+-]?\d+", rest) else float(rest)
        elif keyword == "TEXT":
            raise DcmError(f"line {number}: FESTWERT {block}: TEXT values are not supported (numbers only)")
        elif keyword in ("LANGNAME", "DISPLAYNAME", "FUNKTION", "EINHEIT_W", "VAR"):
            continue
        else:
            raise DcmError(f"line {number}: unexpected {keyword!r} in FESTWERT {block}")
    if block is not None:
        raise DcmError(f"line {start}: FESTWERT {block} has no END")
    if not seen_format:
        raise DcmError("not a DCM 2.0 file: no KONSERVIERUNG_FORMAT 2.0 line")
    return values
