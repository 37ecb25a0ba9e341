"""Process plumbing the services share: a stop event set by SIGINT/SIGTERM, and the batch-order protocol.

Batch orders (`hil plant run --batch`, `hil controller run --batch`) are JSON objects, one per line on
standard input. Each gets exactly one JSON line on standard output, `{"id": <the order's id>, ...reply}`, or
`{"id": ..., "error": "Type: reason"}` when it cannot be carried out; a refused order changes nothing and the
service goes on with the next one.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Callable, Iterable
from typing import TextIO


class ArgvParser(argparse.ArgumentParser):
    """Parses an order's argument list; raises ValueError instead of exiting the service."""

    def __init__(self, prog: str):
        super().__init__(prog=prog, add_help=False)

    def error(self, message):
        raise ValueError(message)


def argv_of(order: dict, key: str) -> list[str]:
    argv = order[key]
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        raise ValueError(f"{key!r} wants a list of argument strings")
    return argv


def serve_orders(handle: Callable[[dict], dict], *, lines: Iterable[str] | None = None, out: TextIO | None = None,
                 stop: threading.Event | None = None) -> None:
    """Answer each order line with `handle(order)` until the input ends (or `stop` is set)."""
    for line in sys.stdin if lines is None else lines:
        if stop is not None and stop.is_set():
            break
        if not line.strip():
            continue
        order_id = None
        try:
            order = json.loads(line)
            if not isinstance(order, dict):
                raise ValueError("an order is a JSON object")
            order_id = order.get("id")
            reply = handle(order)
        except (ValueError, KeyError, TypeError, OSError) as exc:
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps({"id": order_id, **reply}), file=sys.stdout if out is None else out, flush=True)
