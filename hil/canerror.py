"""SocketCAN error frames (linux/can/error.h): the classes and data bytes the local bus's broker sends, and a
node's error state as a client reads it back from them.

An error frame is a classic frame whose can_id carries CAN_ERR_FLAG and a set of class bits (never an
identifier: a class such as CAN_ERR_RESTARTED, 0x100, is also a contract ID), with CAN_ERR_DLC data bytes:
data[1] the controller's state (CAN_ERR_CRTL), data[2] and data[3] a protocol error's type and location
(CAN_ERR_PROT), data[6] and data[7] the transmit and receive error counters (CAN_ERR_CNT). The broker sets
CAN_ERR_CNT on every error frame it sends, so the counters always travel with the news.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

CAN_ERR_FLAG = 0x2000_0000
CAN_ERR_DLC = 8

# Classes (can_id bits).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
CAN_ERR_MASK = 0x1FFF_FFFF

# data[1], CAN_ERR_CRTL.
CAN_ERR_CRTL_UNSPEC = 0x00
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

# data[2], CAN_ERR_PROT: the error's type.
CAN_ERR_PROT_UNSPEC = 0x00
CAN_ERR_PROT_BIT = 0x01
CAN_ERR_PROT_FORM = 0x02
CAN_ERR_PROT_STUFF = 0x04
CAN_ERR_PROT_BIT0 = 0x08
CAN_ERR_PROT_BIT1 = 0x10
CAN_ERR_PROT_OVERLOAD = 0x20
CAN_ERR_PROT_ACTIVE = 0x40
CAN_ERR_PROT_TX = 0x80

# data[3], CAN_ERR_PROT: where in the frame.
CAN_ERR_PROT_LOC_UNSPEC = 0x00
CAN_ERR_PROT_LOC_SOF = 0x03
CAN_ERR_PROT_LOC_ID28_21 = 0x02
CAN_ERR_PROT_LOC_DATA = 0x0A
CAN_ERR_PROT_LOC_CRC_SEQ = 0x08
CAN_ERR_PROT_LOC_CRC_DEL = 0x18
CAN_ERR_PROT_LOC_ACK = 0x19
CAN_ERR_PROT_LOC_ACK_DEL = 0x1B
CAN_ERR_PROT_LOC_EOF = 0x1A

WARNING_LIMIT = 96   # ISO 11898-1: an error counter at or above this warns
PASSIVE_LIMIT = 128  # ... and at or above this the node is error-passive
BUS_OFF_LIMIT = 256  # a transmit error counter above 255 takes it off the bus


class ErrorState(Enum):
    """A CAN node's fault confinement state, as SocketCAN reports it (CAN_STATE_*), in its own words."""

    ACTIVE = "active"
    WARNING = "warning"      # still error-active: a counter has reached 96
    PASSIVE = "passive"
    BUS_OFF = "bus_off"


def state_of(tec: int, rec: int, bus_off: bool = False) -> ErrorState:
    """The state ISO 11898-1 gives a node with these counters."""
    if bus_off or tec >= BUS_OFF_LIMIT:
        return ErrorState.BUS_OFF
    if tec >= PASSIVE_LIMIT or rec >= PASSIVE_LIMIT:
        return ErrorState.PASSIVE
    if tec >= WARNING_LIMIT or rec >= WARNING_LIMIT:
        return ErrorState.WARNING
    return ErrorState.ACTIVE


# A protocol error as the model names it -> (data[2] type, data[3] location). A CRC error has no type bit of its
# own in error.h: drivers report it as an unspecified type at the CRC sequence.
PROT_ERRORS: dict[str, tuple[int, int]] = {
    "bit": (CAN_ERR_PROT_BIT, CAN_ERR_PROT_LOC_UNSPEC),
    "bit0": (CAN_ERR_PROT_BIT0, CAN_ERR_PROT_LOC_UNSPEC),
    "bit1": (CAN_ERR_PROT_BIT1, CAN_ERR_PROT_LOC_UNSPEC),
    "stuff": (CAN_ERR_PROT_STUFF, CAN_ERR_PROT_LOC_UNSPEC),
    "form": (CAN_ERR_PROT_FORM, CAN_ERR_PROT_LOC_UNSPEC),
    "crc": (CAN_ERR_PROT_UNSPEC, CAN_ERR_PROT_LOC_CRC_SEQ),
    "ack": (CAN_ERR_PROT_UNSPEC, CAN_ERR_PROT_LOC_ACK),
    "overload": (CAN_ERR_PROT_OVERLOAD, CAN_ERR_PROT_LOC_UNSPEC),
}


@dataclass(frozen=True, slots=True)
class ErrorFrame:
    """One error frame's content: the class bits (without CAN_ERR_FLAG) and its eight data bytes."""

    classes: int
    data: bytes

    @property
    def can_id(self) -> int:
        return CAN_ERR_FLAG | self.classes


def _counters(data: bytearray, tec: int, rec: int) -> None:
    data[6], data[7] = min(tec, 255), min(rec, 255)


def protocol_error(kind: str, *, transmitter: bool, tec: int, rec: int) -> ErrorFrame:
    """A bus error seen by a node (CAN_ERR_PROT | CAN_ERR_BUSERROR, and CAN_ERR_ACK for a missing
    acknowledgement), with its counters after the error."""
    prot, loc = PROT_ERRORS.get(kind, (CAN_ERR_PROT_UNSPEC, CAN_ERR_PROT_LOC_UNSPEC))
    data = bytearray(CAN_ERR_DLC)
    data[2] = prot | (CAN_ERR_PROT_TX if transmitter else 0)
    data[3] = loc
    _counters(data, tec, rec)
    classes = CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT | (CAN_ERR_ACK if kind == "ack" else 0)
    return ErrorFrame(classes, bytes(data))


LEVELS = ("active", "warning", "passive", "bus_off", "restarted")


def state_change(level: str, *, tec: int, rec: int) -> ErrorFrame:
    """A node's change of level (LEVELS): CAN_ERR_BUSOFF; CAN_ERR_RESTARTED (a bus-off controller restarted: it
    is back on the bus once it has seen 128 x 11 recessive bits, which CAN_ERR_CRTL_ACTIVE then says); or
    CAN_ERR_CRTL with the direction(s) whose counter is at the limit (TX/RX WARNING or PASSIVE) or
    CAN_ERR_CRTL_ACTIVE."""
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; one of {', '.join(LEVELS)}")
    data = bytearray(CAN_ERR_DLC)
    _counters(data, tec, rec)
    if level == "bus_off":
        return ErrorFrame(CAN_ERR_BUSOFF | CAN_ERR_CNT, bytes(data))
    if level == "restarted":
        return ErrorFrame(CAN_ERR_RESTARTED | CAN_ERR_CNT, bytes(data))
    if level == "passive":
        data[1] = (CAN_ERR_CRTL_TX_PASSIVE if tec >= PASSIVE_LIMIT else 0) | (
            CAN_ERR_CRTL_RX_PASSIVE if rec >= PASSIVE_LIMIT else 0)
    elif level == "warning":
        data[1] = (CAN_ERR_CRTL_TX_WARNING if tec >= WARNING_LIMIT else 0) | (
            CAN_ERR_CRTL_RX_WARNING if rec >= WARNING_LIMIT else 0)
    else:
        data[1] = CAN_ERR_CRTL_ACTIVE
    return ErrorFrame(CAN_ERR_CRTL | CAN_ERR_CNT, bytes(data))


@dataclass(frozen=True, slots=True)
class NodeErrorState:
    """What a client knows of its own node from the error frames it was sent."""

    state: ErrorState = ErrorState.ACTIVE
    tec: int = 0
    rec: int = 0


def apply(status: NodeErrorState, classes: int, data: bytes) -> NodeErrorState:
    """`status` after one received error frame (classes without CAN_ERR_FLAG)."""
    tec, rec = status.tec, status.rec
    if classes & CAN_ERR_CNT and len(data) >= 8:
        tec, rec = data[6], data[7]
    state = status.state
    crtl = data[1] if classes & CAN_ERR_CRTL and len(data) >= 2 else 0
    if classes & CAN_ERR_BUSOFF:
        state = ErrorState.BUS_OFF
    elif crtl & CAN_ERR_CRTL_ACTIVE:
        state = ErrorState.ACTIVE
    elif crtl & (CAN_ERR_CRTL_TX_PASSIVE | CAN_ERR_CRTL_RX_PASSIVE):
        state = ErrorState.PASSIVE
    elif crtl & (CAN_ERR_CRTL_TX_WARNING | CAN_ERR_CRTL_RX_WARNING):
        state = ErrorState.WARNING
    elif classes & CAN_ERR_CNT and state is not ErrorState.BUS_OFF:
        state = state_of(tec, rec)   # a bus error's counters may cross a limit before its CRTL frame comes
    return NodeErrorState(state, tec, rec)
