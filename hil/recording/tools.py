"""`hil mcap info | cat | recover`: look into a recording without our services (like the `mcap` CLI, plus the
session's own summary: metadata, attachments, runs and calibration changes)."""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from hil import argtypes
from hil.recording import format as F
from hil.recording.reader import ReadResult, RecordingReadError, read, recover


def summarize(path: str | Path) -> dict:
    """Channels with counts and time spans, duration, metadata, attachments and the calibration log."""
    res = ReadResult()
    counts: Counter = Counter()
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    schema_of: dict[str, str] = {}
    changes = []
    markers = []
    for m in read(path, result=res):
        counts[m.topic] += 1
        first.setdefault(m.topic, m.log_time_ns)
        last[m.topic] = max(last.get(m.topic, 0), m.log_time_ns)
        schema_of[m.topic] = m.schema_name
        if m.topic == F.CALIBRATION_TOPIC:
            changes.append(m.json())
        elif m.topic == F.LOG_TOPIC:
            doc = m.json()
            if doc.get("name") == "marker":
                markers.append(doc["message"])
    start = min(first.values(), default=0)
    end = max(last.values(), default=0)
    return {
        "file": str(path),
        "finished": res.finished,
        "truncated": res.truncated,
        "messages": sum(counts.values()),
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9,
        "channels": [{"topic": t, "schema": schema_of[t], "messages": counts[t],
                      "rate_hz": _rate(counts[t], first[t], last[t])} for t in sorted(counts)],
        "metadata": res.metadata,
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)} for a in res.attachments],
        "calibration_changes": changes,
        "markers": markers,
    }


def _rate(n: int, t0: int, t1: int) -> float:
    return (n - 1) / ((t1 - t0) / 1e9) if n > 1 and t1 > t0 else 0.0


def print_info(info: dict, out=None) -> None:
    w = (out or sys.stdout).write
    w(f"file:        {info['file']}\n")
    state = "finished" if info["finished"] else f"not finished ({info['truncated'] or 'no footer'}); " \
                                                 "`hil mcap recover` makes it a valid file"
    w(f"state:       {state}\n")
    w(f"messages:    {info['messages']}\n")
    w(f"duration:    {info['duration_s']:.3f} s\n")
    w("channels:\n")
    width = max((len(c["topic"]) for c in info["channels"]), default=10)
    for c in info["channels"]:
        w(f"  {c['topic']:<{width}}  {c['messages']:>8} msgs  {c['rate_hz']:>8.2f} Hz  {c['schema']}\n")
    w("attachments:\n")
    for a in info["attachments"]:
        w(f"  {a['name']}  {a['media_type']}  {a['bytes']} B\n")
    w("metadata:\n")
    for name, data in info["metadata"].items():
        w(f"  {name}:\n")
        for k, v in data.items():
            w(f"    {k}: {v if len(v) < 200 else v[:200] + '...'}\n")
    w(f"calibration changes: {len(info['calibration_changes'])}\n")
    for c in info["calibration_changes"]:
        w(f"  v{c['version']} cycle {c['cycle']}: {c['parameter']} {c['old']} -> {c['new']} "
          f"({c['page']}, {c['op']}, source {c['source'] or '?'})\n")
    if info["markers"]:
        w("markers:\n")
        for m in info["markers"]:
            w(f"  {m}\n")


def cmd_info(args) -> int:
    try:
        info = summarize(args.file)
    except RecordingReadError as exc:
        print(f"hil mcap info: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info))
    else:
        print_info(info)
    return 0


def cmd_cat(args) -> int:
    topics = args.topic or None
    try:
        out = sys.stdout
        for n, m in enumerate(read(args.file, topics=topics, include_attachments=False), 1):
            out.write(json.dumps({"topic": m.topic, "log_time_ns": m.log_time_ns, "message": m.json()}) + "\n")
            if args.limit and n >= args.limit:
                break
    except RecordingReadError as exc:
        print(f"hil mcap cat: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    return 0


def cmd_recover(args) -> int:
    try:
        result = recover(args.file, args.output)
    except RecordingReadError as exc:
        print(f"hil mcap recover: {exc}", file=sys.stderr)
        return 2
    how = "was finished" if result.was_finished else f"stopped at: {result.truncated or 'end of file'}"
    print(f"hil mcap recover: {result.messages} messages on {result.channels} channels and {result.attachments} "
          f"attachments written to {result.output} (the source {how})")
    return 0


def add_parsers(sub) -> None:
    """`hil mcap info | cat | recover` under the given subparsers."""
    info = sub.add_parser("info", help="channels, counts, duration, metadata, attachments, calibration changes",
                          description="Summarise a recording (finished or not).")
    info.add_argument("file", help="MCAP file")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=cmd_info)
    cat = sub.add_parser("cat", help="print messages as JSON lines", description="Print a recording's messages "
                         "as JSON lines: {topic, log_time_ns, message}.")
    cat.add_argument("file", help="MCAP file")
    cat.add_argument("--topic", action="append", metavar="T", help="only this topic (repeatable), e.g. /can/raw")
    cat.add_argument("--limit", type=argtypes.number(int, lo=0, hi=10**12), default=0, metavar="N",
                     help="stop after N messages (default 0: all)")
    cat.set_defaults(func=cmd_cat)
    rec = sub.add_parser("recover", help="rewrite a killed recording (no footer) into a valid file",
                         description="Rewrite every complete chunk, attachment and metadata record of a recording "
                                     "that was not finished (SIGKILL, full disk) into a new, valid, indexed file.")
    rec.add_argument("file", help="MCAP file to recover (not modified)")
    rec.add_argument("-o", "--output", type=argtypes.output_path,
                        help="output file (default: FILE's name with .recovered.mcap)")
    rec.set_defaults(func=cmd_recover)
