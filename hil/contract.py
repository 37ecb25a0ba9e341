"""Loading the one CAN contract (dbc/vehicle.dbc). The codec itself is pure: see hil.core.codec."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import cantools

from dbc import VEHICLE_DBC
from hil.core.codec import Codec


class ContractError(ValueError):
    """The DBC cannot be read or is not a valid contract; the message names the file and the problem."""


@lru_cache(maxsize=4)
def load_database(path: str | Path = VEHICLE_DBC):
    """Load and check the DBC once per process (strict: overlapping or oversized signals are errors)."""
    try:
        return cantools.database.load_file(str(path), strict=True)
    except Exception as exc:  # cantools raises its own parse errors, OSError, UnicodeDecodeError
        raise ContractError(f"cannot load the CAN contract {path}: {exc}") from None


def contract_path() -> str | Path:
    """The DBC: dbc/vehicle.dbc, or $HIL_DBC (a fault campaign starts services on a malformed one)."""
    return os.environ.get("HIL_DBC") or VEHICLE_DBC


def load_codec(path: str | Path | None = None) -> Codec:
    """A fresh codec (with its own transmit counters) over the cached database."""
    path = contract_path() if path is None else path
    try:
        return Codec(load_database(path))
    except ContractError:
        raise
    except (KeyError, ValueError, AttributeError, TypeError) as exc:
        raise ContractError(f"the CAN contract {path} is not usable: {exc}") from None
