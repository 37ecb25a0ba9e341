"""End-to-end protection of CAN frames: AUTOSAR E2E Profile 1, data ID mode BOTH (E2E_P01_DATAID_BOTH).

Byte 0 of a protected frame is the CRC-8 of the SAE J1850 polynomial 0x1D (not reflected) with start value
0x00 and no final XOR, as E2E_P01Protect computes it, over the message's 16-bit data ID (low byte, then high
byte) followed by bytes 1..n-1 of the frame. Folding the data ID into the CRC means a frame that arrives under
the wrong CAN ID fails its check even when its bytes are intact. The alive counter sits in the low nibble of
byte 1 and counts 0..14, then 0 again; 15 is never sent and never valid. An independent Profile 1 checker
(PyPI autosar-e2e, `e2e.p01.e2e_p01_check`) accepts every frame (tests/test_e2e.py).

`crc8_j1850` is the plain CRC-8 SAE J1850 (start and final XOR 0xFF, check value 0x4B) over the same table.
"""

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF          # plain SAE J1850
CRC8_XOROUT = 0xFF
P01_CRC_INIT = 0x00       # Profile 1
P01_CRC_XOROUT = 0x00
COUNTER_MODULO = 15       # Profile 1's counter runs 0..14
COUNTER_INVALID = 15


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table(CRC8_POLY)


def crc8_j1850(data: bytes | bytearray, crc: int = CRC8_INIT) -> int:
    """CRC-8 SAE J1850 of `data`; the check value of b"123456789" is 0x4B."""
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ CRC8_XOROUT


def e2e_crc(data_id: int, payload: bytes | bytearray) -> int:
    """CRC of a protected frame: `payload` is the frame without its CRC byte (bytes 1..n-1)."""
    return e2e_crc_from(e2e_crc_seed(data_id), payload)


def e2e_crc_seed(data_id: int) -> int:
    """The CRC register after the data ID, constant per message (for `e2e_crc_from`)."""
    crc = _TABLE[P01_CRC_INIT ^ (data_id & 0xFF)]
    return _TABLE[crc ^ ((data_id >> 8) & 0xFF)]


def e2e_crc_from(seed: int, payload: bytes | bytearray) -> int:
    """`e2e_crc` continued from a message's `e2e_crc_seed`."""
    table = _TABLE
    crc = seed
    for byte in payload:
        crc = table[crc ^ byte]
    return crc ^ P01_CRC_XOROUT


def counter_delta(previous: int, current: int) -> int:
    """Steps from `previous` to `current` on the wrapping alive counter (0 means repeated)."""
    return (current - previous) % COUNTER_MODULO
