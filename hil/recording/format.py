"""The layout of a session recording: MCAP channels, their JSON schemas and the JSON of their messages.

Every channel uses schema encoding ``jsonschema`` and message encoding ``json`` (docs/design.md §6), so Foxglove,
``mcap`` and any JSON tool read a recording without our code:

=======================  ==========================================================================
topic                    message
=======================  ==========================================================================
``/can/raw``             every frame on the bus: ROS ``can_msgs/Frame`` field names (``id``,
                         ``is_extended``, ``is_error``, ``is_rtr``, ``dlc``, ``data`` as base64) plus
                         ``timestamp_ns`` (the bus receive time), ``sender`` (from the DBC; ``""`` for an
                         unknown ID) and ``channel``
``/can/<MESSAGE>``       one per DBC message: its physical signal values (DBC units) and ``e2e``, the
                         receiver's verdict (``ok``, ``crc``, ``counter``, ``dlc``, ``range``, ...); a frame
                         that fails its check still shows what it decodes to, or nulls
``/hil/...``             the Zenoh telemetry of the topic table under its key (``/hil/plant/state``,
                         ``/hil/controller/health``, ...), each payload as a JSON object with its field
                         names; null stands for NaN or an infinity
``/calibration/log``     every applied parameter change (``hil.telemetry.payloads.CalibChange``)
``/log``                 ``foxglove.Log``: events of the services, user markers and comments
=======================  ==========================================================================

Log times are wall-clock nanoseconds (``time.time_ns``); ``/can/raw`` carries the bus timestamp too.
Attachments: ``vehicle.dbc``, ``parameters.json`` (both pages at the start); metadata ``session``.
"""

from __future__ import annotations

import base64
import functools
import json
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import msgspec

from hil.core.codec import MessageSpec

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
PROFILE = ""  # no ROS profile: plain JSON channels

RAW_TOPIC = "/can/raw"
CALIBRATION_TOPIC = "/calibration/log"
LOG_TOPIC = "/log"
FRAME_TOPIC_PREFIX = "/can/"
METADATA_NAME = "session"
DBC_ATTACHMENT = "vehicle.dbc"
PARAMS_ATTACHMENT = "parameters.json"
A2L_ATTACHMENT = "vehicle.a2l"


def frame_topic(message_name: str) -> str:
    return f"{FRAME_TOPIC_PREFIX}{message_name}"


def telemetry_topic(zenoh_key: str) -> str:
    return "/" + zenoh_key.strip("/")


def zenoh_key_of(topic: str) -> str:
    return topic.lstrip("/")


@dataclass(frozen=True)
class Channel:
    """What the writer needs to register one channel: topic, schema name and the JSON schema."""

    topic: str
    schema_name: str
    schema: dict

    @property
    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema, separators=(",", ":")).encode()


# --- /can/raw ---------------------------------------------------------------------------------------------

RAW_SCHEMA: dict = {
    "title": "hil4ws.CanFrame",
    "description": "One CAN frame as the recorder received it (ROS can_msgs/Frame field names).",
    "type": "object",
    "properties": {
        "timestamp_ns": {"type": "integer", "description": "bus receive time, ns since the epoch"},
        "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended": {"type": "boolean"},
        "is_error": {"type": "boolean"},
        "is_rtr": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        "data": {"type": "string", "contentEncoding": "base64"},
        "sender": {"type": "string", "description": "DBC transmitter of the ID, '' if unknown"},
        "channel": {"type": "string"},
    },
    "required": ["timestamp_ns", "id", "is_extended", "is_error", "is_rtr", "dlc", "data", "sender", "channel"],
    "additionalProperties": False,
}
RAW_CHANNEL = Channel(RAW_TOPIC, "hil4ws.CanFrame", RAW_SCHEMA)


def raw_frame_json(*, timestamp_ns: int, frame_id: int, data: bytes, is_extended: bool = False,
                   is_error: bool = False, is_rtr: bool = False, dlc: int | None = None, sender: str = "",
                   channel: str = "") -> bytes:
    # msgspec writes bytes as base64, as the schema's contentEncoding says.
    return _encode({"timestamp_ns": timestamp_ns, "id": frame_id, "is_extended": is_extended, "is_error": is_error,
                    "is_rtr": is_rtr, "dlc": len(data) if dlc is None else dlc, "data": bytes(data),
                    "sender": sender, "channel": channel})


def raw_frame_template(*, frame_id: int, is_extended: bool = False, is_error: bool = False, is_rtr: bool = False,
                       sender: str = "", channel: str = "") -> bytes:
    """``raw_frame_json`` of one kind of frame with its three variable fields left open: ``template %
    (timestamp_ns, dlc, base64.b64encode(data))`` is byte for byte ``raw_frame_json`` of that frame (integer
    ``timestamp_ns`` and ``dlc``), at half its cost; the recorder writes about 1100 of these a second."""
    def lit(value) -> bytes:
        return _encode(value).replace(b"%", b"%%")

    return (b'{"timestamp_ns":%d,"id":' + lit(frame_id) + b',"is_extended":' + lit(is_extended)
            + b',"is_error":' + lit(is_error) + b',"is_rtr":' + lit(is_rtr) + b',"dlc":%d,"data":"%s","sender":'
            + lit(sender) + b',"channel":' + lit(channel) + b"}")


class RawFrame(msgspec.Struct, kw_only=True):
    """One ``/can/raw`` message as its readers take it (``decode_raw_frame``): ``data`` is base64 in the JSON,
    bytes here. Only ``id`` is required; a field the recorder always writes and a record lacks takes its
    default (``timestamp_ns`` None: the reader falls back to the record's log time). ``sender`` is not read."""

    id: int
    timestamp_ns: int | None = None
    is_extended: bool = False
    is_error: bool = False
    is_rtr: bool = False
    dlc: int | None = None
    data: bytes = b""
    channel: str = ""


decode_raw_frame = msgspec.json.Decoder(RawFrame).decode
RawFrameError = msgspec.DecodeError  # what decode_raw_frame raises for a record that is not a CAN frame


def raw_frame_data(message: dict) -> bytes:
    return base64.b64decode(message["data"])


# --- /can/<MESSAGE> ---------------------------------------------------------------------------------------

E2E_VERDICTS = ("ok", "dlc", "crc", "range", "counter_freeze", "counter_jump")
_NUMBER_OR_NULL = {"type": ["number", "null"]}


def frame_channel(spec: MessageSpec) -> Channel:
    props: dict[str, Any] = {
        "timestamp_ns": {"type": "integer", "description": "bus receive time, ns since the epoch"},
        "e2e": {"type": "string", "description": "receiver's verdict on the frame (ok, or what failed)"},
    }
    for sig in spec.signals:
        props[sig.name] = {**_NUMBER_OR_NULL, "description": sig.unit or ""}
    schema = {
        "title": f"hil4ws.can.{spec.name}",
        "description": f"DBC message {spec.name} (0x{spec.frame_id:03X}) in physical units",
        "type": "object", "properties": props, "required": ["timestamp_ns", "e2e"],
        "additionalProperties": False,
    }
    return Channel(frame_topic(spec.name), f"hil4ws.can.{spec.name}", schema)


def frame_json(timestamp_ns: int, verdict: str, values: dict[str, float] | None) -> bytes:
    doc: dict[str, Any] = {"timestamp_ns": timestamp_ns, "e2e": verdict}
    if values:
        doc.update(values)  # msgspec writes NaN and infinities as null
    return _encode(doc)


def frame_values(data: bytes, log_time_ns: int) -> tuple[int, dict] | None:
    """A ``/can/<MESSAGE>`` record as its readers (the tables and MF4 of ``hil export``) take it: its bus time
    (``log_time_ns`` if it has none) and its JSON object, signal values by name (null: not decoded) and ``e2e``;
    None if it is not a JSON object."""
    doc = json_object(data)
    return None if doc is None else (doc.get("timestamp_ns", log_time_ns), doc)


def json_object(data: bytes) -> dict | None:
    """A record's JSON object; None if it is not one."""
    try:
        doc = _decode(data)
    except msgspec.DecodeError:
        return None
    return doc if isinstance(doc, dict) else None


# --- telemetry: msgspec structs as JSON objects ----------------------------------------------------------


def _nullable_numbers(node: Any) -> Any:
    """Floats may be NaN or infinite in our payloads; JSON has no such numbers, so they travel as null."""
    if isinstance(node, dict):
        out = {k: _nullable_numbers(v) for k, v in node.items()}
        if out.get("type") == "number":
            out["type"] = ["number", "null"]
        return out
    if isinstance(node, list):
        return [_nullable_numbers(v) for v in node]
    return node


_encode = msgspec.json.Encoder().encode
_decode = msgspec.json.Decoder().decode
_FLAT: set[type] = set()  # payload types without nested structs: encoded straight from their fields


def _register_flat(cls: type[msgspec.Struct]) -> None:
    if all(not (isinstance(f.type, type) and issubclass(f.type, msgspec.Struct)) for f in msgspec.structs.fields(cls)):
        _FLAT.add(cls)


@functools.cache
def _object_struct(cls: type[msgspec.Struct]) -> type[msgspec.Struct]:
    """The same fields as ``cls`` as a JSON *object* struct (our wire structs are array-like)."""
    fields = []
    for f in msgspec.structs.fields(cls):
        if f.default is not msgspec.NODEFAULT:
            fields.append((f.name, f.type, f.default))
        elif f.default_factory is not msgspec.NODEFAULT:
            fields.append((f.name, f.type, msgspec.field(default_factory=f.default_factory)))
        else:
            fields.append((f.name, f.type))
    return msgspec.defstruct(cls.__name__, fields, kw_only=True, forbid_unknown_fields=True)


def payload_schema(cls: type[msgspec.Struct]) -> dict:
    _register_flat(cls)
    doc = msgspec.json.schema(_object_struct(cls))
    defs = doc.get("$defs", {})
    root = dict(defs.pop(cls.__name__))
    root["title"] = f"hil4ws.{cls.__name__}"
    if cls.__doc__:
        root["description"] = " ".join(cls.__doc__.split())
    root["additionalProperties"] = False
    if defs:
        root["$defs"] = defs
    return _nullable_numbers(root)


def payload_channel(zenoh_key: str, cls: type[msgspec.Struct]) -> Channel:
    _register_flat(cls)
    return Channel(telemetry_topic(zenoh_key), f"hil4ws.{cls.__name__}", payload_schema(cls))


def _json_value(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, IntEnum):
        return int(v)
    if isinstance(v, tuple | list):
        return [_json_value(x) for x in v]
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, msgspec.Struct):
        return payload_dict(v)
    return v


def payload_dict(payload: msgspec.Struct) -> dict:
    return {f: _json_value(getattr(payload, f)) for f in payload.__struct_fields__}


def payload_json(payload: msgspec.Struct) -> bytes:
    if type(payload) in _FLAT:
        return _encode(msgspec.structs.asdict(payload))  # enums as ints, tuples as arrays, NaN as null
    return _encode(payload_dict(payload))


def payload_from_json(data: bytes | str | dict, cls: type[msgspec.Struct]):
    """A recorded telemetry message back into its wire struct (null -> NaN where the field is a float)."""
    doc = json.loads(data) if not isinstance(data, dict) else data
    types = {f.name: f.type for f in msgspec.structs.fields(cls)}
    restored = {k: _restore(v, types.get(k)) for k, v in doc.items()}
    obj = msgspec.convert(restored, _object_struct(cls), strict=False)
    return cls(**msgspec.structs.asdict(obj))


def _restore(v: Any, typ: Any) -> Any:
    if v is None and typ is float:
        return math.nan
    if isinstance(v, list):
        return [math.nan if x is None else x for x in v]
    return v


# --- parameters.json attachment --------------------------------------------------------------------------

PARAMS_FORMAT = "hil4ws-controller-pages"


def params_attachment(*, version: int, working: dict, reference: dict, specs: list[dict] | None = None) -> bytes:
    """Both calibration pages of the controller at the start of a recording, with the parameter version."""
    return json.dumps({"format": PARAMS_FORMAT, "param_version": version, "working": working,
                       "reference": reference, "specs": specs or []}, indent=1).encode()


# --- /log: foxglove.Log ------------------------------------------------------------------------------------


class LogLevel(IntEnum):
    """foxglove.Log levels."""

    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


LOG_SCHEMA: dict = {
    "title": "foxglove.Log",
    "description": "A log message (foxglove.Log)",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                       "nsec": {"type": "integer", "minimum": 0}},
                      "required": ["sec", "nsec"]},
        "level": {"type": "integer", "enum": [int(x) for x in LogLevel]},
        "message": {"type": "string"},
        "name": {"type": "string"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}
LOG_CHANNEL = Channel(LOG_TOPIC, "foxglove.Log", LOG_SCHEMA)

_LEVEL_OF_SEVERITY = {10: LogLevel.DEBUG, 20: LogLevel.INFO, 30: LogLevel.WARNING, 40: LogLevel.ERROR,
                      50: LogLevel.FATAL}


def log_json(*, time_ns: int, level: LogLevel, message: str, name: str) -> bytes:
    return json.dumps({"timestamp": {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000},
                       "level": int(level), "message": message, "name": name, "file": "", "line": 0},
                      separators=(",", ":")).encode()


def log_level_of_severity(severity: int) -> LogLevel:
    return _LEVEL_OF_SEVERITY.get(int(severity), LogLevel.UNKNOWN)
