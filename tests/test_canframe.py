"""hil.core.canframe against an encoder written here from ISO 11898-1's frame layout, CRC-15 by polynomial
long division, stuffing by literally inserting bits, and reference figures from published sources."""

from __future__ import annotations

import random

import pytest

from hil.core.canframe import (
    Frame,
    arbitration_key,
    arbitration_rank,
    crc15,
    frame_bitstream,
    frame_length_bits,
    id_key,
    stuff_bits,
    stuffed_index,
)

# x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1, the CAN generator, all 16 coefficients
GENERATOR = [1, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0, 1, 1, 0, 0, 1]


def ref_crc(bits: list[int]) -> int:
    """Remainder of M(x) * x^15 divided by the generator, over GF(2)."""
    work = list(bits) + [0] * 15
    for i in range(len(bits)):
        if work[i]:
            for j, g in enumerate(GENERATOR):
                work[i + j] ^= g
    return int("".join(map(str, work[-15:])), 2)


def ref_fields(frame: Frame) -> list[int]:
    """SOF..end of CRC, field by field."""
    def field(value: int, width: int) -> list[int]:
        return [int(c) for c in format(value, f"0{width}b")]

    rtr = 1 if frame.remote else 0
    sof, srr, ide, r0, r1 = 0, 1, 1, 0, 0
    if frame.extended:
        bits = [sof, *field(frame.can_id >> 18, 11), srr, ide, *field(frame.can_id & 0x3FFFF, 18), rtr, r1, r0,
                *field(frame.dlc, 4)]
    else:
        bits = [sof, *field(frame.can_id, 11), rtr, 0, r0, *field(frame.dlc, 4)]
    if not frame.remote:
        for byte in frame.data:
            bits += field(byte, 8)
    return bits + field(ref_crc(bits), 15)


def ref_stuff(bits: list[int]) -> list[int]:
    """The bits as a transmitter sends them: a complement after five equal bits, counting stuff bits."""
    out: list[int] = []
    run_value, run = None, 0
    for bit in bits:
        out.append(bit)
        run = run + 1 if bit == run_value else 1
        run_value = bit
        if run == 5:
            out.append(1 - bit)
            run_value, run = 1 - bit, 1
    return out


def ref_length(frame: Frame) -> int:
    return len(ref_stuff(ref_fields(frame))) + 1 + 1 + 1 + 7 + 3


def check(frame: Frame) -> None:
    bits = ref_fields(frame)
    assert frame_bitstream(frame) == bits, frame
    assert crc15(bits[:-15]) == ref_crc(bits[:-15])
    assert stuff_bits(bits) == len(ref_stuff(bits)) - len(bits), frame
    assert frame_length_bits(frame) == ref_length(frame), frame


def test_crc_check_value_from_the_crc_catalogue():
    # CRC-15/CAN in Greg Cook's catalogue of parametrised CRCs: check = 0x059E over ASCII "123456789"
    bits = [int(c) for byte in b"123456789" for c in format(byte, "08b")]
    assert ref_crc(bits) == 0x059E
    assert crc15(bits) == 0x059E


def test_small_stuffing_cases_by_hand():
    assert stuff_bits([0, 0, 0, 0]) == 0
    assert stuff_bits([0] * 5) == 1                  # the stuff bit after the last bit is sent too
    assert stuff_bits([0] * 10) == 2
    assert stuff_bits([0] * 5 + [1] * 4) == 2        # the stuff bit 1 opens the run of ones: 1 + 4 = 5
    assert stuff_bits([0] * 5 + [0] * 4) == 1        # after the stuff bit, four zeros are only four
    assert stuff_bits([1, 0] * 20) == 0


@pytest.mark.parametrize("extended", [False, True])
@pytest.mark.parametrize("remote", [False, True])
@pytest.mark.parametrize("dlc", range(9))
def test_every_format_and_dlc(extended, remote, dlc):
    top = (1 << 29) - 1 if extended else (1 << 11) - 1
    ids = [0, top, 0x555 & top, 0x2AA & top, 0x15555555 & top, 0x0AAAAAAA & top, 0x123 & top]
    patterns = [b"\x00", b"\xff", b"\x55", b"\xaa", b"\x0f", b"\xf0", b"\x81"]
    for can_id in ids:
        for pattern in patterns:
            check(Frame(can_id, extended, remote, dlc, b"" if remote else pattern * dlc))


def test_ten_thousand_random_frames():
    rng = random.Random(20261)
    for _ in range(10_000):
        extended = rng.random() < 0.5
        remote = rng.random() < 0.15
        dlc = rng.randrange(9)
        can_id = rng.randrange(1 << (29 if extended else 11))
        data = b"" if remote else bytes(rng.choice((0, 0xFF, rng.randrange(256))) for _ in range(dlc))
        check(Frame(can_id, extended, remote, dlc, data))


# Wire lengths (intermission included) that can-utils' can_frame_length(CFL_EXACT) printed for these frames
# (canframelen.c of the can-utils tree of 2026-05, built on its own and fed the frames; nothing of it is
# committed here). For remote frames can-utils counts `len` data bytes, so only DLC 0 is comparable.
CAN_UTILS_EXACT = [
    (Frame(0x000), 53),
    (Frame(0x7FF), 50),
    (Frame(0x123, remote=True), 48),
    (Frame(0x100, dlc=1, data=b"\x01"), 58),
    (Frame(0x0AA, dlc=2, data=b"\xaa\x55"), 65),
    (Frame(0x123, dlc=8, data=bytes(8)), 125),
    (Frame(0x123, dlc=8, data=b"\x55" * 8), 112),
    (Frame(0x123, dlc=8, data=b"\xff" * 8), 124),
    (Frame(0x000, dlc=8, data=bytes(8)), 127),
    (Frame(0x7FF, dlc=8, data=b"\xff" * 8), 126),
    (Frame(0x7E0, dlc=8, data=bytes.fromhex("02010C0000000000")), 123),
    (Frame(0x0, extended=True), 74),
    (Frame(0x1FFFFFFF, extended=True, dlc=8, data=b"\xff" * 8), 149),
    (Frame(0x18DAF110, extended=True, dlc=8, data=bytes.fromhex("0210030000000000")), 144),
]


@pytest.mark.parametrize(("frame", "bits"), CAN_UTILS_EXACT)
def test_lengths_match_can_utils_exact_mode(frame, bits):
    assert frame_length_bits(frame) == bits
    assert ref_length(frame) == bits


def test_two_frames_counted_by_hand():
    # ID 0x123 = 001 0010 0011, DLC 8 = 1000, CRC from the long division above.
    # (a) eight 0x00: SOF 0 | 00100100011 | RTR IDE r0 000 | 1000 | 64 x 0 | CRC 0x044E = 000010001001110.
    #     Runs: 000 1 00 1 000 11 000 1, then DLC's three zeros + 64 data zeros + the CRC's four leading
    #     zeros = 71 zeros, then 1 000 1 00 111 0. Only the 71 zeros stuff: after 5, then every 5 more:
    #     1 + (71 - 5) // 5 = 14 stuff bits. 98 bits + 14 + 13 = 125.
    a = Frame(0x123, dlc=8, data=bytes(8))
    assert crc15(frame_bitstream(a)[:-15]) == 0x044E
    assert stuff_bits(frame_bitstream(a)) == 14
    assert frame_length_bits(a) == 125
    # (b) eight 0x55: the data alternates; CRC 0x657F = 110010101111111. Runs: 000 1 00 1 000 11 000 1,
    #     0000 (DLC's zeros + the first data bit), alternating data, then the last data 1 + CRC 11 = 111,
    #     00 1 0 1 0, and 1111111: seven ones take one stuff bit. 98 + 1 + 13 = 112.
    b = Frame(0x123, dlc=8, data=b"\x55" * 8)
    assert crc15(frame_bitstream(b)[:-15]) == 0x657F
    assert stuff_bits(frame_bitstream(b)) == 1
    assert frame_length_bits(b) == 112


def test_stuffed_index_maps_to_the_wire():
    rng = random.Random(5)
    for _ in range(300):
        dlc = rng.randrange(9)
        frame = Frame(rng.randrange(0x800), dlc=dlc, data=bytes(rng.choice((0, 0xFF)) for _ in range(dlc)))
        bits = ref_fields(frame)
        index = rng.randrange(len(bits))
        # the wire position of bits[index]: stuffing the bits before it, plus a stuff bit due after them
        assert stuffed_index(bits, index) == len(ref_stuff(bits[:index]))
        assert ref_stuff(bits)[stuffed_index(bits, index)] == bits[index]


def test_arbitration_order():
    def std(can_id, **kw):
        return Frame(can_id, **kw)

    def ext(can_id, **kw):
        return Frame(can_id, extended=True, **kw)

    # Worked out bit by bit: the first differing arbitration bit decides, dominant (0) wins; a standard
    # frame's RTR meets an extended frame's SRR (recessive), then its IDE (dominant) beats the extended IDE.
    expected = [
        std(0x000), std(0x000, remote=True), ext(0), ext(0, remote=True), ext(1),
        std(0x100), std(0x100, remote=True), ext(0x100 << 18), ext((0x100 << 18) | 1), std(0x101),
        std(0x7FF, remote=True), ext(0x7FF << 18), ext(0x1FFFFFFF),
    ]
    shuffled = list(expected)
    random.Random(3).shuffle(shuffled)
    assert sorted(shuffled, key=arbitration_key) == expected
    assert len(arbitration_key(std(0x100))) == 13 and len(arbitration_key(ext(0))) == 32


def test_arbitration_rank_orders_as_the_key():
    rng = random.Random(9)
    frames = []
    for _ in range(2000):
        extended = rng.random() < 0.5
        can_id = rng.randrange(1 << (29 if extended else 11))
        if rng.random() < 0.3:  # share base IDs between formats often
            can_id = (rng.randrange(4) << 18) if extended else rng.randrange(4)
        frames.append(Frame(can_id, extended=extended, remote=rng.random() < 0.3))
    assert sorted(frames, key=arbitration_key) == sorted(frames, key=arbitration_rank)


def test_id_key_marks_extended_ids():
    assert id_key(Frame(0x123)) == 0x123
    assert id_key(Frame(0x123, extended=True)) == 0x8000_0123


@pytest.mark.parametrize("kwargs", [
    {"can_id": 0x800}, {"can_id": -1}, {"can_id": 0x2000_0000, "extended": True},
    {"can_id": 1, "dlc": 9, "data": bytes(9)}, {"can_id": 1, "dlc": 2, "data": b"\x00"},
    {"can_id": 1, "remote": True, "dlc": 1, "data": b"\x00"},
])
def test_invalid_frames_are_refused(kwargs):
    with pytest.raises(ValueError):
        Frame(**kwargs)


def test_frame_accepts_bytearray_and_stays_hashable():
    frame = Frame(0x10, dlc=2, data=bytearray(b"\x01\x02"))
    assert frame.data == b"\x01\x02" and isinstance(frame.data, bytes)
    assert hash(frame) == hash(Frame(0x10, dlc=2, data=b"\x01\x02"))
