"""The one line a finished run is told in: `hil plant serve` prints it, its ``run_end`` event carries it and
`hil up` echoes it, so the terminal and the dashboard's event list read the same text.

    run 3 finished: hdlc 90 km/h, mu 0.85, proposed, param version 2: passed; 0 cones struck, peak |beta|
    1.52 deg, peak |a_y| 0.78 g                                                       (printed as one line)

The strategy and the parameter version are what the controller's CTRL_STATUS frames said during the run:
strategies it switched between read ``proposed/mpc``, a version a calibration bumped mid-run ``2-3``, and
``–`` (hil.core.numbers.MISSING) stands for none heard. The verdict is the plant's own words (passed, failed:
what struck, timed out ...) and may hold ``;``: `RUN_LINE` anchors on the fixed tail to read it back.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from hil.core.numbers import MISSING, counted, fmt
from hil.core.types import Strategy

# Named groups are the fields, as text; fullmatch a whole line.
RUN_LINE = re.compile(
    r"run (?P<run>\d+) finished: (?P<manoeuvre>\S+) (?P<speed_kmh>\S+) km/h, mu (?P<mu>\S+), "
    r"(?P<strategy>[^,]+), param version (?P<param_version>[^:]+): (?P<verdict>.+); "
    r"(?P<cones>\d+) cones? struck, peak \|beta\| (?P<peak_beta_deg>\S+) deg, peak \|a_y\| (?P<peak_a_y_g>\S+) g")


def strategy_name(value: int) -> str:
    """CTRL_STATUS.Strategy as the command line spells it (``proposed``), or the raw number outside the enum."""
    try:
        return Strategy(value).name.lower()
    except ValueError:
        return str(value)


def format_run_line(*, run_id: int, manoeuvre: str, speed_kmh: float, mu: float, strategies: Sequence[int],
                    param_versions: tuple[int, int] | None, verdict: str, cones_struck: int, peak_beta_deg: float,
                    peak_a_y_g: float) -> str:
    """The run's line (module docstring). `param_versions`: the first and the last version heard in the run."""
    strategy = "/".join(strategy_name(s) for s in strategies) or MISSING
    if param_versions is None:
        version = MISSING
    else:
        first, last = param_versions
        version = str(last) if first == last else f"{first}-{last}"
    return (f"run {run_id} finished: {manoeuvre} {fmt(speed_kmh, sig=4)} km/h, mu {fmt(mu, sig=3)}, {strategy}, "
            f"param version {version}: {verdict}; {counted(cones_struck, 'cone')} struck, "
            f"peak |beta| {fmt(peak_beta_deg, 2)} deg, peak |a_y| {fmt(peak_a_y_g, 2)} g")


def is_run_line(line: str) -> bool:
    return RUN_LINE.fullmatch(line) is not None


__all__ = ["RUN_LINE", "format_run_line", "is_run_line", "strategy_name"]
