"""argparse types for every `hil` option: values are checked where they are parsed, in the user's units, so a bad
option is refused at once with exit code 2 and a message naming it, before any process starts or any run is
computed.

`number(...)` makes a type for a bounded int or float (NaN and infinities are never numbers here);
`port`, `seconds`, `kmh`, `percent`, `bitrate` are the common ones; `choice_list(...)` takes a comma-separated list of
choices; `output_path` and `output_dir` check at parse time that the path can be written (by trying, since root
passes every permission check), `channel_name` keeps bus channel names from walking the file system;
`scheduler_address` checks a Dask scheduler's tcp://HOST:PORT.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from hil.core.numbers import fmt

ArgType = Callable[[str], object]


def number(kind: type = float, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
           hi_open: bool = False, unit: str = "", what: str | None = None) -> ArgType:
    """A type accepting a finite ``kind`` (int or float) within [lo, hi] (open ends where said)."""
    noun = what or ("a whole number" if kind is int else "a number")
    unit_s = f" {unit}" if unit else ""
    left, right = ("(" if lo_open else "["), (")" if hi_open else "]")
    span = f"{left}{'-inf' if lo is None else fmt(lo, None)}, {'inf' if hi is None else fmt(hi, None)}{right}{unit_s}"

    def parse(text: str):
        try:
            v = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}") from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not {noun}")
        low_bad = lo is not None and (v <= lo if lo_open else v < lo)
        high_bad = hi is not None and (v >= hi if hi_open else v > hi)
        if low_bad or high_bad:
            raise argparse.ArgumentTypeError(f"{text}{unit_s} is not in {span}")
        return v

    parse.__name__ = noun.replace(" ", "_")  # argparse names the type in some messages
    parse.span = span  # for --help texts and tests
    return parse


port = number(int, lo=1, hi=65535, what="a port number")
seconds = number(float, lo=0, hi=86_400 * 7, lo_open=True, unit="s", what="a number of seconds")
kmh = number(float, lo=0, hi=250, lo_open=True, unit="km/h", what="a speed in km/h")
percent = number(float, lo=0, hi=100, lo_open=True, unit="%", what="a percentage")
count = number(int, lo=1, hi=10**9, what="a whole number")
MAX_BITRATE_BPS = 1_000_000   # classic CAN's fastest
# A CAN bus's bit rate; 0 is the local bus's instant relay. Every refusal names the range.
bitrate = number(int, lo=0, hi=MAX_BITRATE_BPS, unit="bit/s",
                 what=f"a whole number of bit/s in [0, {MAX_BITRATE_BPS}]")


def choice_list(choices: tuple[str, ...], *, what: str, refused: dict[str, str] | None = None) -> ArgType:
    """A type accepting a comma-separated list of ``choices`` (a ``what`` each), returned as a list in the order
    given, each once; a value in ``refused`` is refused with its reason."""
    refused = refused or {}

    def parse(text: str) -> list[str]:
        out = []
        for token in (t.strip() for t in text.split(",")):
            if token in refused:
                raise argparse.ArgumentTypeError(refused[token])
            if token not in choices:
                raise argparse.ArgumentTypeError(f"unknown {what} {token!r}; choose from {', '.join(choices)} "
                                                 "(comma-separated for several)")
            if token not in out:
                out.append(token)
        return out

    parse.__name__ = f"{what}_list"
    return parse


def _expanded(text: str) -> Path:
    """``text`` as a path with ``~`` and ``~user`` expanded; a ``~user`` that names nobody is refused."""
    try:
        return Path(text).expanduser()
    except RuntimeError:  # pathlib: "Could not determine home directory."
        raise argparse.ArgumentTypeError(f"{text[:80]}: cannot expand {text.split('/')[0][:40]!r} "
                                         "(no such user or no home directory)") from None


def _os_errors_refused(check: ArgType) -> ArgType:
    """A path type whose look at the file system raises OSError (a name too long for it, ENAMETOOLONG; a loop of
    symbolic links) refuses the value, as any other bad value, instead of escaping argparse as a traceback."""

    def parse(text: str):
        try:
            return check(text)
        except OSError as exc:
            raise argparse.ArgumentTypeError(f"{text[:80]}{'...' if len(text) > 80 else ''}: "
                                             f"{exc.strerror or exc}") from None

    parse.__name__ = check.__name__
    parse.__doc__ = check.__doc__
    return parse


@_os_errors_refused
def channel_name(text: str) -> str:
    """A bus channel: an interface or broker name (letters, digits, '-', '_', '.'), or an absolute socket path in
    an existing directory; never a relative path or one with '..'."""
    if "/" in text:
        p = Path(text)
        if not p.is_absolute() or ".." in p.parts:
            raise argparse.ArgumentTypeError(f"{text!r}: a socket path must be absolute and without '..'")
        if not p.parent.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r}: directory {p.parent} does not exist")
        return text
    if not text or text in (".", "..") or not all(c.isalnum() or c in "-_." for c in text) or len(text) > 64:
        raise argparse.ArgumentTypeError(f"{text!r}: a channel is a name of letters, digits, '-', '_', '.' (at most "
                                         "64), or an absolute socket path")
    return text


def _writable_below(directory: Path, text: str) -> str:
    """Refuse ``text`` unless a file can be created in the nearest existing ancestor of ``directory``."""
    base = directory
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: {base} is not a directory")
    try:
        with tempfile.NamedTemporaryFile(dir=base, prefix=".hil-write-check-"):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text}: cannot write in {base}: {exc.strerror or exc}") from None
    return text


@_os_errors_refused
def output_path(text: str) -> str:
    """A file to be written: its directory exists and is writable, or can be created (checked by trying)."""
    p = _expanded(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: is a directory, not a file")
    return _writable_below(p.parent.resolve(), text)


@_os_errors_refused
def output_dir(text: str) -> str:
    """A directory to write into: it exists and is writable, or can be created under a writable one."""
    p = _expanded(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: exists and is not a directory")
    return _writable_below(p.resolve(), text)


@_os_errors_refused
def input_file(text: str) -> str:
    """A file to be read: it exists, is a file and can be opened."""
    p = _expanded(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text}: not a file")
    if not os.access(p, os.R_OK):
        raise argparse.ArgumentTypeError(f"{text}: not readable")
    return text


@_os_errors_refused
def input_dir(text: str) -> str:
    """A directory to be read: it exists and is a directory."""
    p = _expanded(text)
    if not p.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such directory")
    if not p.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: not a directory")
    return text


def scheduler_address(text: str) -> str:
    """A Dask scheduler: ``tcp://HOST:PORT`` (or ``HOST:PORT``), HOST an IPv4 address, a bracketed IPv6 address
    or a host name; returns the ``tcp://`` form. Only the address is checked here; reaching it is the command's
    job, with a time limit."""
    want = "want tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786"
    scheme, sep, rest = text.strip().rpartition("://")
    if sep and scheme != "tcp":
        raise argparse.ArgumentTypeError(f"{text!r}: only tcp:// scheduler addresses are supported ({want})")
    host, colon, port_text = rest.rpartition(":")
    if not colon or not host or "/" in rest:
        raise argparse.ArgumentTypeError(f"{text!r} is not a scheduler address ({want})")
    if host.startswith("["):
        if not host.endswith("]"):
            raise argparse.ArgumentTypeError(f"{text!r}: an IPv6 host is written [ADDR] ({want})")
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: {host} is not an IPv6 address") from None
    elif not all(c.isalnum() or c in "-." for c in host) or len(host) > 253 or host.startswith(("-", ".")):
        raise argparse.ArgumentTypeError(f"{text!r}: {host!r} is not a host name or IP address ({want})")
    try:
        p = port(port_text)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: port {exc}") from None
    return f"tcp://{host}:{p}"
