"""The local bus's wire protocol, version 2: what the broker (hil.localbroker) and its clients (hil.localbus)
write to each other on the bus socket, and where the sockets are.

1. On connect the broker writes one 16-byte GREETING: `b"hil-lbus"`, the version (2), the nodes' transmit
   queue in frames (SocketCAN's txqueuelen: a node holds that many behind the one in its controller, so it may
   have one more in flight; 0 on an instant bus, which has no queue) and the bus bit rate in bit/s (0: every
   frame is relayed at once, without wire time).
2. A client joins the bus as a named node with a JOIN control record (a 16-byte record whose can_id is
   CTRL_ID, which no frame has: an extended remote error frame) followed by the name, padded to 16 bytes. The
   broker answers with a JOINED record (flags F_JOINED) followed by the name it gave the node (unique on the
   bus), padded to 32 bytes. From then on the client receives every frame the bus carries. A client that sends
   frames without joining is a nameless sender ("clientN") and receives nothing.
3. Client to broker: frames as SocketCAN's 16-byte `struct can_frame` (FRAME), one record per frame.
4. Broker to client: 32-byte RECORDs, each a `struct can_frame` followed by the broker's CLOCK_MONOTONIC time
   of the frame's end on the wire in ns (on an instant bus: when the broker relayed it) and flags:
   F_CONFIRM on the client's own frame, echoed when it has left the bus (what SocketCAN's MSG_CONFIRM marks);
   F_DROPPED on the client's own frame that never will: refused (its transmit queue was full, the node was
   bus-off, or it was no frame a classic bus carries), or flushed from the queue when the node went bus-off
   (those come as CTRL_ID records: only their number is known). Error frames (CAN_ERR_FLAG, hil.canerror)
   come as ordinary records, each to the node it concerns.

Beside the bus socket `can-<name>.sock` lies the broker's control socket `can-<name>.ctl` (hil.busctl).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import can

from hil.argtypes import MAX_BITRATE_BPS  # noqa: F401 (the protocol's limit)

VERSION = 2
MAGIC = b"hil-lbus"
GREETING = struct.Struct("=8sHHI")      # magic, version, tx_queue_frames, bitrate_bps
FRAME = struct.Struct("=IB3x8s")        # struct can_frame: can_id | flags, len, __pad, __res0, len8_dlc, data[8]
RECORD = struct.Struct("=IB3x8sQI4x")   # struct can_frame, end of frame on the wire (CLOCK_MONOTONIC ns), flags
TAIL = struct.Struct("=QI4x")           # what RECORD adds to a FRAME
FRAME_SIZE = FRAME.size
RECORD_SIZE = RECORD.size
CAN_EFF_FLAG = 0x8000_0000
CAN_RTR_FLAG = 0x4000_0000
CAN_ERR_FLAG = 0x2000_0000
CAN_EFF_MASK = 0x1FFF_FFFF
CTRL_ID = 0xFFFF_FFFF
OP_JOIN = 1                             # FRAME's len byte of a control record
JOIN_OWN = 0x01                         # JOIN data[1]: echo own frames even on an instant bus
F_CONFIRM = 0x01
F_DROPPED = 0x02
F_JOINED = 0x100
MAX_NAME = 32
# The greeting of an instant bus (bit rate 0).
HELLO = GREETING.pack(MAGIC, VERSION, 0, 0)


def socket_dir() -> Path:
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return Path(runtime) / "hil" if runtime else Path(f"/tmp/hil-{os.getuid()}")


def socket_path(channel: str) -> Path:
    if "/" in channel:
        return Path(channel)
    if not channel or not all(c.isalnum() or c in "-_." for c in channel):
        raise ValueError(f"local bus channel {channel!r} must be a name of letters, digits, '-', '_', '.' "
                         "or a socket path")
    return socket_dir() / f"can-{channel}.sock"


def control_path(channel: str) -> Path:
    """The control socket beside the bus socket: `can-<name>.ctl` (a path ending in .sock: .ctl instead)."""
    path = socket_path(channel)
    return path.with_suffix(".ctl") if path.suffix == ".sock" else path.with_name(path.name + ".ctl")


def check_node_name(name: str) -> str:
    if not name or len(name) > MAX_NAME or not all(c.isalnum() or c in "-_." for c in name):
        raise ValueError(f"node name {name!r} must be 1-{MAX_NAME} letters, digits, '-', '_' or '.'")
    return name


def padded(data: bytes, size: int) -> bytes:
    return data + bytes(-len(data) % size)


def join_record(name: str, *, own: bool = False) -> bytes:
    raw = check_node_name(name).encode()
    return FRAME.pack(CTRL_ID, OP_JOIN, bytes([len(raw), JOIN_OWN if own else 0]) + bytes(6)) + padded(raw, FRAME_SIZE)


def joined_record(index: int, name: str) -> bytes:
    raw = name.encode()
    return RECORD.pack(CTRL_ID, 0, struct.pack("=HB5x", index, len(raw)), 0, F_JOINED) + padded(raw, RECORD_SIZE)


def greeting(bitrate_bps: int, tx_queue_frames: int) -> bytes:
    return GREETING.pack(MAGIC, VERSION, tx_queue_frames if bitrate_bps else 0, bitrate_bps)


def can_id_of(msg: can.Message) -> int:
    can_id = msg.arbitration_id & CAN_EFF_MASK
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    elif msg.arbitration_id > 0x7FF:
        raise can.CanOperationError(f"standard ID 0x{msg.arbitration_id:X} exceeds 11 bits")
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    return can_id


def pack(msg: can.Message) -> bytes:
    if msg.is_fd:
        raise can.CanOperationError("the local bus carries classic CAN frames only, not CAN FD")
    if len(msg.data) > 8 and not msg.is_remote_frame:
        raise can.CanOperationError(f"a classic CAN frame holds at most 8 data bytes, not {len(msg.data)}")
    dlc = msg.dlc if msg.is_remote_frame else len(msg.data)
    return FRAME.pack(can_id_of(msg), dlc, bytes(msg.data))
