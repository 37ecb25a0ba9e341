"""Loading the one CAN contract (dbc/vehicle.dbc). The codec itself is pure: see hil.core.codec."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cantools

from dbc import VEHICLE_DBC
from hil.core.codec import Codec


@lru_cache(maxsize=4)
def load_database(path: str | Path = VEHICLE_DBC):
    """Load and check the DBC once per process (strict: overlapping or oversized signals are errors)."""
    return cantools.database.load_file(str(path), strict=True)


def load_codec(path: str | Path = VEHICLE_DBC) -> Codec:
    """A fresh codec (with its own transmit counters) over the cached database."""
    return Codec(load_database(path))
