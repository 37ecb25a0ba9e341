"""The one number formatter and the one value-equality rule of the project.

Reports, tables, argument errors and the A2L all print numbers; they differ only in the style asked
for, never in how a missing or non-finite value reads, so every caller goes through ``fmt``.
"""

from __future__ import annotations

import math

MISSING = "–"


def fmt(v, nd: int | None = 2, *, sig: int | None = None, missing: str = MISSING) -> str:
    """``v`` as text: ``nd`` decimals, or ``sig`` significant digits when given.

    None and non-finite floats read ``missing``; bools read yes/no; ints print whole. ``nd=None`` and
    no ``sig`` prints an integral float as a whole number and any other as Python's shortest
    round-trip repr (the A2L and argument-range style: exact, never rounded).
    """
    if v is None:
        return missing
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    x = float(v)
    if not math.isfinite(x):
        return missing
    if sig is not None:
        return f"{x:.{sig}g}"
    if nd is None:
        return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)
    return f"{x:.{nd}f}"


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and its noun in the right number: "1 cone", "2 cones" (``plural`` when not noun + "s")."""
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def same(a, b) -> bool:
    """Equality where NaN equals NaN (a recorded NaN replayed as NaN is the same value)."""
    if a == b:
        return True
    return isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)


__all__ = ["MISSING", "counted", "fmt", "same"]
