"""Classic CAN frames bit by bit (ISO 11898-1): the bit stream, CRC-15, bit stuffing and the wire length.

Bit values are 0 for dominant and 1 for recessive. The stream from SOF to the end of the CRC sequence is

- 11-bit ID: SOF, ID[10..0], RTR, IDE = 0, r0, DLC[3..0], data (each byte MSB first), CRC[14..0];
- 29-bit ID: SOF, base ID = ID[28..18], SRR = 1, IDE = 1, ID[17..0], RTR, r1, r0, DLC, data, CRC.

The CRC covers SOF to the last data bit before stuffing (polynomial 0x4599, register starting at 0). Stuffing
runs over SOF..CRC: after five equal bits the transmitter inserts one of the other value, and that stuff
bit counts as the first of the next run; a stuff bit due after the last CRC bit is sent too. On the wire a
frame is the stuffed SOF..CRC plus CRC delimiter, ACK slot, ACK delimiter (3), EOF (7) and intermission (3).

`frame_length_bits` is the same figure as can-utils' `can_frame_length(..., CFL_EXACT, CAN_MTU)`
(canframelen.c, `cfl_exact`, read in the can-utils tree of 2026-05), which `canbusload -e` sums per second:
it counts the stuffed SOF..CRC, then 3 + 7 + 3, so it includes the 3-bit intermission. One difference: for a
remote frame can-utils encodes `len` data bytes (a remote frame's DLC, with whatever the data array holds),
where ISO sends no data field; our lengths agree with it for every data frame and for remote frames of DLC 0.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

SFF_MAX_ID = 0x7FF
EFF_MAX_ID = 0x1FFF_FFFF
MAX_DLC = 8
CRC15_POLY = 0x4599
# CRC delimiter, ACK slot, ACK delimiter, EOF, intermission: the unstuffed tail of every frame
TAIL_BITS = 3 + 7 + 3
INTERMISSION_BITS = 3
# The longest classic frame on the wire: a 29-bit ID, 8 data bytes, worst-case stuffing, intermission
# included (can-utils' CFL_WORSTCASE for EFF: 80 + 10 * 8).
MAX_FRAME_BITS = 160
EFF_FLAG = 0x8000_0000


@dataclass(frozen=True, slots=True)
class Frame:
    """A classic CAN frame: `dlc` data bytes in `data` (a remote frame has a DLC and no data)."""

    can_id: int
    extended: bool = False
    remote: bool = False
    dlc: int = 0
    data: bytes = b""

    def __post_init__(self) -> None:
        limit = EFF_MAX_ID if self.extended else SFF_MAX_ID
        if not 0 <= self.can_id <= limit:
            kind = "29-bit" if self.extended else "11-bit"
            raise ValueError(f"can_id {self.can_id:#x} is not a {kind} identifier (0..{limit:#x})")
        if not 0 <= self.dlc <= MAX_DLC:
            raise ValueError(f"dlc {self.dlc} is outside 0..{MAX_DLC} (classic CAN)")
        if not isinstance(self.data, bytes):
            object.__setattr__(self, "data", bytes(self.data))
        want = 0 if self.remote else self.dlc
        if len(self.data) != want:
            what = "a remote frame carries no data" if self.remote else f"dlc {self.dlc} needs {self.dlc} bytes"
            raise ValueError(f"{len(self.data)} data bytes: {what}")


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = (crc << 1) ^ CRC15_POLY if crc & 0x4000 else crc << 1
        table.append(crc & 0x7FFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc15(bits: Sequence[int]) -> int:
    """CAN's CRC-15 of a bit sequence (first bit first)."""
    crc = 0
    for bit in bits:
        feedback = bit ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if feedback & 1:
            crc ^= CRC15_POLY
    return crc


def _crc15_bytes(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc = _CRC_TABLE[((crc >> 7) ^ byte) & 0xFF] ^ ((crc << 8) & 0x7FFF)
    return crc


def _payload(frame: Frame) -> tuple[int, int]:
    """SOF..last data bit as an integer (first bit most significant) and its length in bits."""
    rtr = 1 if frame.remote else 0
    if frame.extended:
        base, ext = frame.can_id >> 18, frame.can_id & 0x3FFFF
        # SOF(0) base(11) SRR(1) IDE(1) ext(18) RTR r1(0) r0(0) DLC(4)
        head = (base << 27) | (0b11 << 25) | (ext << 7) | (rtr << 6) | frame.dlc
        nhead = 39
    else:
        # SOF(0) ID(11) RTR IDE(0) r0(0) DLC(4)
        head = (frame.can_id << 7) | (rtr << 6) | frame.dlc
        nhead = 19
    ndata = 0 if frame.remote else 8 * frame.dlc
    value = (head << ndata) | int.from_bytes(frame.data, "big") if ndata else head
    return value, nhead + ndata


def _sof_to_crc(frame: Frame) -> tuple[int, int]:
    """SOF..end of CRC (unstuffed) as an integer, first bit most significant, and its length in bits."""
    value, nbits = _payload(frame)
    # leading zeros leave a CRC register that starts at 0 unchanged, so pad to whole bytes for the table
    crc = _crc15_bytes(value.to_bytes((nbits + 7) // 8, "big"))
    return (value << 15) | crc, nbits + 15


def _bit_string(frame: Frame) -> str:
    value, nbits = _sof_to_crc(frame)
    return format(value, f"0{nbits}b")


def frame_bitstream(frame: Frame) -> list[int]:
    """The unstuffed bits from SOF to the end of the CRC sequence (0 = dominant)."""
    return [int(c) for c in _bit_string(frame)]


_RUNS = re.compile(r"0+|1+")


def _stuff_count(bits: str) -> int:
    # Walk the runs of equal bits: a run of n bits that starts `carry` bits deep (1 when a stuff bit of the
    # same value precedes it, else 0) holds a stuff bit after 5 - carry bits and then after every 5 more.
    count = carry = 0
    for match in _RUNS.finditer(bits):
        n = match.end() - match.start()
        first = 5 - carry
        if n < first:
            carry = 0
            continue
        stuffed = 1 + (n - first) // 5
        count += stuffed
        carry = 1 if (n - first) % 5 == 0 else 0
    return count


def stuff_bits(bits: Sequence[int]) -> int:
    """How many stuff bits a transmitter inserts into `bits` (SOF..CRC), a trailing one included."""
    return _stuff_count("".join("1" if b else "0" for b in bits))


def stuffed_index(bits: Sequence[int], index: int) -> int:
    """Position on the wire (stuff bits counted, SOF = 0) of the unstuffed bit `bits[index]`."""
    if not 0 <= index < len(bits):
        raise IndexError(f"bit {index} is outside 0..{len(bits) - 1}")
    head = list(bits[:index])
    stuffed = _stuff_count("".join("1" if b else "0" for b in head))
    # a stuff bit due right after bits[index - 1] goes before bits[index]; _stuff_count counted it already
    return index + stuffed


def _stuff_table() -> tuple[int, ...]:
    # The stuffing state after a bit: (value, run length 0..4); a run reaching 5 takes a stuff bit of the other
    # value, which starts the next run at length 1. Entry [state * 256 + byte] = next state * 16 + stuff bits.
    table = []
    for state in range(10):
        for byte in range(256):
            value, run, count = state // 5, state % 5, 0
            for shift in range(7, -1, -1):
                bit = (byte >> shift) & 1
                run = run + 1 if bit == value else 1
                value = bit
                if run == 5:
                    count += 1
                    value, run = 1 - bit, 1
            table.append((value * 5 + run) * 16 + count)
    return tuple(table)


_STUFF_TABLE = _stuff_table()
# SOF is dominant, so recessive-ending alternating padding before it (no run of 5) leaves its count exact
_PAD = 0x55


def frame_length_bits(frame: Frame) -> int:
    """Bit times the frame occupies the bus: stuffed SOF..CRC, then 3 + 7 + 3 (intermission included)."""
    value, nbits = _sof_to_crc(frame)
    pad = -nbits % 8
    padded = ((_PAD & ((1 << pad) - 1)) << nbits) | value
    state = 5  # recessive, run 0: the padding's first bit opens a run
    stuffed = 0
    table = _STUFF_TABLE
    for byte in padded.to_bytes((nbits + pad) // 8, "big"):
        entry = table[state * 256 + byte]
        state, stuffed = entry >> 4, stuffed + (entry & 15)
    return nbits + stuffed + TAIL_BITS


def id_key(frame: Frame) -> int:
    """The ID as SocketCAN's can_id carries it: CAN_EFF_FLAG (0x80000000) set for a 29-bit ID."""
    return frame.can_id | EFF_FLAG if frame.extended else frame.can_id


def data_field_start(frame: Frame) -> int:
    """Index in `frame_bitstream` of the first data bit (the first CRC bit when there is no data)."""
    return 39 if frame.extended else 19


def arbitration_key(frame: Frame) -> tuple[int, ...]:
    """The bits that decide arbitration; the lexicographically smaller key wins the bus.

    For an 11-bit frame that is ID, RTR and IDE (IDE is in the control field, but it meets the SRR/IDE of
    an extended frame with the same base ID, so a standard frame beats it: data or remote).
    """
    rtr = 1 if frame.remote else 0
    if frame.extended:
        base, ext = frame.can_id >> 18, frame.can_id & 0x3FFFF
        bits = [(base >> i) & 1 for i in range(10, -1, -1)] + [1, 1]
        return (*bits, *((ext >> i) & 1 for i in range(17, -1, -1)), rtr)
    return (*((frame.can_id >> i) & 1 for i in range(10, -1, -1)), rtr, 0)


def arbitration_rank(frame: Frame) -> int:
    """`arbitration_key` as one integer with the same order (lower wins), for the hot path."""
    rtr = 1 if frame.remote else 0
    if frame.extended:
        base, ext = frame.can_id >> 18, frame.can_id & 0x3FFFF
        return (base << 21) | (0b11 << 19) | (ext << 1) | rtr
    return (frame.can_id << 21) | (rtr << 20)
