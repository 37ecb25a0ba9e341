"""XCP 1.x protocol constants (ASAM MCD-1 XCP, classic CAN: MAX_CTO = MAX_DTO = 8, Intel byte order).

Packet identifiers of the slave->master direction: 0xFF positive response (RES), 0xFE error (ERR), 0xFD event
(EV), 0xFC service request (SERV); 0x00..0xFB are DAQ packets whose first byte is the absolute ODT number
(identification field IDF_ABS_ODT_NUMBER). Master->slave packets 0xC0..0xFF are commands; below that STIM.
"""

from __future__ import annotations

from enum import IntEnum

PID_RES = 0xFF
PID_ERR = 0xFE
PID_EV = 0xFD
PID_SERV = 0xFC
MAX_DAQ_PID = 0xFB   # DAQ packet identifiers 0x00..0xFB: at most 252 ODTs in total
MAX_CTO = 8
MAX_DTO = 8
PROTOCOL_LAYER_VERSION = 1
TRANSPORT_LAYER_VERSION = 1
XCP_DRIVER_VERSION = 0x10  # GET_COMM_MODE_INFO: driver version 1.0 (BCD-ish: major.minor nibbles)
DOWNLOAD_MAX_BYTES = MAX_CTO - 2      # DOWNLOAD / DOWNLOAD_NEXT: PID, n, then at most 6 data bytes
UPLOAD_MAX_BYTES = MAX_CTO - 1        # UPLOAD without slave block mode: at most 7 bytes per response

# SET_CAL_PAGE / GET_CAL_PAGE mode bits
CAL_PAGE_ECU = 0x01
CAL_PAGE_XCP = 0x02
CAL_PAGE_ALL = 0x80


class Cmd(IntEnum):
    CONNECT = 0xFF
    DISCONNECT = 0xFE
    GET_STATUS = 0xFD
    SYNCH = 0xFC
    GET_COMM_MODE_INFO = 0xFB
    GET_ID = 0xFA
    SET_REQUEST = 0xF9
    GET_SEED = 0xF8
    UNLOCK = 0xF7
    SET_MTA = 0xF6
    UPLOAD = 0xF5
    SHORT_UPLOAD = 0xF4
    BUILD_CHECKSUM = 0xF3
    TRANSPORT_LAYER_CMD = 0xF2
    USER_CMD = 0xF1
    DOWNLOAD = 0xF0
    DOWNLOAD_NEXT = 0xEF
    DOWNLOAD_MAX = 0xEE
    SHORT_DOWNLOAD = 0xED
    MODIFY_BITS = 0xEC
    SET_CAL_PAGE = 0xEB
    GET_CAL_PAGE = 0xEA
    GET_PAG_PROCESSOR_INFO = 0xE9
    GET_SEGMENT_INFO = 0xE8
    GET_PAGE_INFO = 0xE7
    SET_SEGMENT_MODE = 0xE6
    GET_SEGMENT_MODE = 0xE5
    COPY_CAL_PAGE = 0xE4
    CLEAR_DAQ_LIST = 0xE3
    SET_DAQ_PTR = 0xE2
    WRITE_DAQ = 0xE1
    SET_DAQ_LIST_MODE = 0xE0
    GET_DAQ_LIST_MODE = 0xDF
    START_STOP_DAQ_LIST = 0xDE
    START_STOP_SYNCH = 0xDD
    GET_DAQ_CLOCK = 0xDC
    READ_DAQ = 0xDB
    GET_DAQ_PROCESSOR_INFO = 0xDA
    GET_DAQ_RESOLUTION_INFO = 0xD9
    GET_DAQ_LIST_INFO = 0xD8
    GET_DAQ_EVENT_INFO = 0xD7
    FREE_DAQ = 0xD6
    ALLOC_DAQ = 0xD5
    ALLOC_ODT = 0xD4
    ALLOC_ODT_ENTRY = 0xD3
    LEVEL_1_COMMAND = 0xC0   # GET_VERSION and other 2-byte commands


class Err(IntEnum):
    CMD_SYNCH = 0x00          # the answer to SYNCH
    CMD_BUSY = 0x10
    DAQ_ACTIVE = 0x11
    PGM_ACTIVE = 0x12
    CMD_UNKNOWN = 0x20
    CMD_SYNTAX = 0x21
    OUT_OF_RANGE = 0x22
    WRITE_PROTECTED = 0x23
    ACCESS_DENIED = 0x24
    ACCESS_LOCKED = 0x25
    PAGE_NOT_VALID = 0x26
    MODE_NOT_VALID = 0x27
    SEGMENT_NOT_VALID = 0x28
    SEQUENCE = 0x29
    DAQ_CONFIG = 0x2A
    MEMORY_OVERFLOW = 0x30
    GENERIC = 0x31
    VERIFY = 0x32


class GetIdType(IntEnum):
    ASCII_TEXT = 0
    ASAM_MC2_NAME = 1   # the A2L file name without path and extension
    ASAM_MC2_UPLOAD = 4  # the A2L file itself, uploaded from the MTA the answer sets
    EPK = 5


# SET_REQUEST mode bits; the event the slave sends once calibration data is stored
STORE_CAL_REQ = 0x01
EV_STORE_CAL = 0x03

# TRANSPORT_LAYER_CMD sub-commands of XCP on CAN
TL_GET_SLAVE_ID = 0xFF


class UserCmd(IntEnum):
    """USER_CMD sub-commands: a calibration data set written between BEGIN and END applies whole or not at all."""

    BEGIN_DATA_SET = 0x01
    END_DATA_SET = 0x02
    ABORT_DATA_SET = 0x03


class ChecksumType(IntEnum):
    XCP_ADD_44 = 0x06
    XCP_CRC_32 = 0x09


# Time units of DAQ timestamps (GET_DAQ_RESOLUTION_INFO) and event cycles (GET_DAQ_EVENT_INFO)
TIME_UNIT_NS = {0: 1, 1: 10, 2: 100, 3: 1_000, 4: 10_000, 5: 100_000, 6: 1_000_000, 7: 10_000_000,
                8: 100_000_000, 9: 1_000_000_000}


def res(*payload: int) -> bytes:
    """A positive response: 0xFF and its payload bytes."""
    return bytes((PID_RES, *payload))


def err(code: Err, *extra: int) -> bytes:
    """An error packet: 0xFE, the error code, optional bytes (e.g. the expected block length)."""
    return bytes((PID_ERR, int(code), *extra))
