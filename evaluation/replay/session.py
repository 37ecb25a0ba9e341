"""A recording read for a replay: its CAN frames in bus order, the controller's parameters at its start, the
calibration log, what the controller's deadline cycles ran on (its ``deadline_mid_cycle`` events), and (for a
resimulation) the run infos and the plant's and controller's states."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from controller_svc.node import DEADLINE_EVENT, parse_deadline_event
from hil.recording import format as F
from hil.recording.reader import ReadResult, read

_json = msgspec.json.decode


class ReplayError(ValueError):
    """The recording cannot be replayed (what is missing is said)."""


@dataclass
class Session:
    """What a replay needs from a recording."""

    frames: list[tuple[int, int, bytes]]                  # (bus time ns, id, data) in bus order
    initial_working: dict[str, float | int] | None        # parameters at the recording's start
    initial_version: int
    changes: list[dict]                                   # working-page CalibChange dicts, version order
    run_infos: list[dict]
    plant_states: list[dict]
    controller_states: list[dict]
    notes: list[str] = field(default_factory=list)
    # (cycle, plant frames of its cycle it ran on) of each deadline cycle the controller ran on part of a cycle
    deadline_views: list[tuple[int, int]] = field(default_factory=list)


def load_session(path: str | Path, *, with_states: bool = False) -> Session:
    """The session of the recording at ``path``; ``with_states``: the plant and controller states too."""
    res = ReadResult()
    plant_topic, ctrl_topic = F.telemetry_topic("hil/plant/state"), F.telemetry_topic("hil/controller/state")
    events_topic = F.telemetry_topic("hil/controller/events")
    topics = [F.RAW_TOPIC, F.CALIBRATION_TOPIC, F.telemetry_topic("hil/plant/run_info"), events_topic]
    if with_states:
        topics += [plant_topic, ctrl_topic]
    frames, changes, runs, plant, ctrl, views = [], [], [], [], [], []
    raw_topic, decode = F.RAW_TOPIC, F.decode_raw_frame
    skipped = 0
    for m in read(path, topics=topics, result=res):
        if m.topic == raw_topic:
            try:
                fr = decode(m.data)
            except F.RawFrameError:
                skipped += 1
                continue
            if not fr.is_extended and not fr.is_error and not fr.is_rtr:
                frames.append((m.log_time_ns if fr.timestamp_ns is None else fr.timestamp_ns, fr.id, fr.data))
        elif m.topic == F.CALIBRATION_TOPIC:
            changes.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
        elif m.topic == events_topic:
            view = _deadline_view(m.data)
            if view is not None:
                views.append(view)
        elif m.topic == plant_topic:
            plant.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
        elif m.topic == ctrl_topic:
            ctrl.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
        else:
            runs.append({**_json(m.data), "_log_time_ns": m.log_time_ns})
    if not frames:
        raise ReplayError(f"{path}: no CAN frames recorded (/can/raw is empty)")
    notes = []
    if res.truncated:
        notes.append(f"the file was not finished ({res.truncated}); replaying what it holds")
    if skipped:
        notes.append(f"{skipped} {F.RAW_TOPIC} messages were not CAN frames and were skipped")
    working, version = _start_parameters(res, notes)
    working_changes = sorted((c for c in changes if c["page"] == "working"), key=lambda c: c["version"])
    if working is not None:
        for c in reversed([c for c in working_changes if c["version"] <= version]):
            working[c["parameter"]] = c["old"]  # the attachment was taken after these: roll them back
    return Session(frames, working, version, working_changes, runs, plant, ctrl, notes, views)


def _deadline_view(data: bytes) -> tuple[int, int] | None:
    try:
        event = _json(data)
    except msgspec.DecodeError:
        return None
    if not isinstance(event, dict) or event.get("code") != DEADLINE_EVENT:
        return None
    return parse_deadline_event(str(event.get("message", "")))


def _start_parameters(res: ReadResult, notes: list[str]) -> tuple[dict | None, int]:
    """The working page and version of the parameters.json attachment ((None, 0) and a note without one)."""
    att = next((a for a in res.attachments if a.name == F.PARAMS_ATTACHMENT), None)
    if att is None:
        notes.append("no parameters.json attachment (the controller never answered the recorder): "
                     "starting from the default parameters")
        return None, 0
    doc = json.loads(att.data)
    return dict(doc["working"]), int(doc["param_version"])
