"""Bus load of a CAN message set (classic CAN, 11-bit IDs).

Frame lengths follow can-utils' canframelen.h: with worst-case bit stuffing and the interframe space an
11-bit-ID frame of n data bytes takes 55 + 10·n bit times; without stuffing it takes 47 + 8·n.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from .codec import MessageSpec


def frame_bits_worst(n_bytes: int) -> int:
    return 55 + 10 * n_bytes


def frame_bits_nominal(n_bytes: int) -> int:
    return 47 + 8 * n_bytes


@dataclass(frozen=True, kw_only=True)
class MessageLoad:
    name: str
    frame_id: int
    length: int
    cycle_ms: float
    bits_worst: int
    bits_nominal: int
    load_worst_pct: float
    load_nominal_pct: float


def message_set_load(specs: Iterable[MessageSpec], bitrate_bps: int = 500_000) -> list[MessageLoad]:
    """Per-message load of the cyclic messages in `specs` (event messages have no cycle and are left out)."""
    rows = []
    for spec in sorted(specs, key=lambda s: s.frame_id):
        if not spec.cycle_ns:
            continue
        period_s = spec.cycle_ns / 1e9
        worst, nominal = frame_bits_worst(spec.length), frame_bits_nominal(spec.length)
        rows.append(MessageLoad(
            name=spec.name, frame_id=spec.frame_id, length=spec.length, cycle_ms=spec.cycle_ns / 1e6,
            bits_worst=worst, bits_nominal=nominal,
            load_worst_pct=100.0 * worst / (bitrate_bps * period_s),
            load_nominal_pct=100.0 * nominal / (bitrate_bps * period_s),
        ))
    return rows


def measured_load_pct(frame_lengths: Iterable[int], duration_s: float, bitrate_bps: int = 500_000) -> float:
    """Worst-case load implied by frames observed over `duration_s` (their data lengths)."""
    if duration_s <= 0:
        raise ValueError("duration_s must be positive")
    bits = sum(frame_bits_worst(n) for n in frame_lengths)
    return 100.0 * bits / (bitrate_bps * duration_s)
