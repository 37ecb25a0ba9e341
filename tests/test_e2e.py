from hypothesis import given
from hypothesis import strategies as st

from hil.core.e2e import counter_delta, crc8_j1850, e2e_crc


def crc8_bitwise(data: bytes) -> int:
    """Reference CRC-8 SAE J1850 computed bit by bit, independent of the table-driven code."""
    crc = 0xFF
    for byte in data:
        for i in range(7, -1, -1):
            bit = (byte >> i) & 1
            top = (crc >> 7) & 1
            crc = (crc << 1) & 0xFF
            if top ^ bit:
                crc ^= 0x1D
    return crc ^ 0xFF


def test_crc8_j1850_check_value():
    # The published check value of CRC-8/SAE-J1850 for the ASCII string "123456789".
    assert crc8_j1850(b"123456789") == 0x4B


@given(st.binary(min_size=0, max_size=16))
def test_table_crc_matches_bitwise_reference(data):
    assert crc8_j1850(data) == crc8_bitwise(data)


@given(st.integers(0, 0xFFFF), st.binary(min_size=7, max_size=7))
def test_data_id_is_folded_in_low_byte_first(data_id, payload):
    assert e2e_crc(data_id, payload) == crc8_bitwise(bytes([data_id & 0xFF, data_id >> 8]) + payload)


def test_counter_delta_wraps():
    assert counter_delta(15, 0) == 1
    assert counter_delta(3, 3) == 0
    assert counter_delta(14, 2) == 4
