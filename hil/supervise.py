"""The one child-process harness: start a child, wait for the line that says it is ready, keep the tail of its
output for error messages, stop it by its PID; and free loopback ports for the children to listen on.

Lifeline: with ``lifeline=True`` (the default) the child's standard input is a pipe whose write end only this
process holds. However this process ends (SIGKILL included), the kernel closes that end and the child reads end
of file. A Python module watches it by running under ``python -m hil.proc MODULE ...`` (`module_argv`), or by
watching its own stdin (the local bus broker's ``--stdin-lifeline``, a batch service's order pipe); it then stops
as on SIGTERM (hil.proc). The same pipe carries orders where a child reads them (`Child.send_line`).

Output: by default the child's stdout and stderr, merged, are read by a thread into `Child.lines` (the last
`max_lines`), each line also handed to ``on_line``; either stream can go to a file or nowhere instead.

Stop: by PID, never by name: SIGTERM (or the signal given), SIGKILL once the timeout has passed, then the exit
code. `stop_all` asks every child first, newest first, and then waits for each.
"""

from __future__ import annotations

import collections
import contextlib
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO

LINES = "lines"             # a stream read into Child.lines
STDOUT = subprocess.STDOUT  # stderr merged into stdout
DEVNULL = subprocess.DEVNULL
KILL_WAIT_S = 10.0          # after SIGKILL: the kernel ends it at once; this only bounds a zombie's reaping
READER_JOIN_S = 2.0         # a child that exited: its last lines are read within this


def module_argv(module: str, *args: str, lifeline: bool = True) -> list[str]:
    """``python -m MODULE ARGS``; with `lifeline`, under hil.proc's watch of the stdin pipe, so that the child
    ends when this process ends."""
    return [sys.executable, "-m", *(["hil.proc"] if lifeline else []), module, *args]


class Child:
    """One started process: its output lines, its ready line, its stop. Made by `start`."""

    def __init__(self, name: str, proc: subprocess.Popen, stream: IO[str] | None, *, max_lines: int,
                 on_line: Callable[[str], None] | None, stderr_path: Path | None, stderr_file: IO[str] | None):
        self.name = name
        self.proc = proc
        self.stop_timeout_s: float | None = None   # stop_all's wait for this child, when not its own default
        self._lines: collections.deque[str] = collections.deque(maxlen=max_lines)
        self.received = 0            # lines read so far, including those no longer in `lines`
        self.stderr_path = stderr_path
        self._stderr_file = stderr_file
        self._on_line = on_line
        self._cursor = 0             # next_line's position, in lines received
        self._eof = stream is None
        self._changed = threading.Condition()
        self._reader = None
        if stream is not None:
            self._reader = threading.Thread(target=self._read, args=(stream,), name=f"{name}-output", daemon=True)
            self._reader.start()

    def _read(self, stream: IO[str]) -> None:
        try:
            for raw in stream:
                line = raw.rstrip("\n")
                with self._changed:
                    self._lines.append(line)
                    self.received += 1
                    self._changed.notify_all()
                if self._on_line is not None:
                    self._on_line(line)
        except (OSError, ValueError):   # the pipe was closed under us at stop
            pass
        finally:
            with self._changed:
                self._eof = True
                self._changed.notify_all()

    @property
    def lines(self) -> list[str]:
        """The last output lines (a copy: the reader thread goes on appending)."""
        with self._changed:
            return list(self._lines)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    # ------------------------------------------------------------------------------------------------ output
    def wait_line(self, marker: str, timeout_s: float, *, tick: Callable[[], None] | None = None,
                  stop: threading.Event | None = None) -> str | None:
        """The first output line containing `marker` (the child's ready line), or None when the child exited
        without one, `timeout_s` passed or `stop` was set. `tick` is called about every 50 ms meanwhile."""
        deadline = time.monotonic() + timeout_s
        exited_by = None   # an exited child's last lines are still on their way: read them until this
        scanned = 0
        while True:
            with self._changed:
                first = self.received - len(self._lines)
                for line in list(self._lines)[max(scanned - first, 0):]:
                    if marker in line:
                        return line
                scanned = self.received
                now = time.monotonic()
                if self.proc.poll() is not None:
                    exited_by = exited_by or now + READER_JOIN_S
                    if self._eof or now >= exited_by:
                        return None
                if now >= deadline or (stop is not None and stop.is_set()):
                    return None
                self._changed.wait(min(deadline - now, 0.05))
            if tick is not None:
                tick()

    def next_line(self, timeout_s: float) -> str | None:
        """The next output line not yet returned here; None at the end of the output. Raises TimeoutError when
        none comes within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while self._cursor >= self.received:
                if self._eof:
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"{self.name}: no output within {timeout_s:g} s")
                self._changed.wait(left)
            first = self.received - len(self._lines)
            self._cursor = max(self._cursor, first)
            line = self._lines[self._cursor - first]
            self._cursor += 1
            return line

    def tail(self, n: int = 20) -> str:
        """The last `n` output lines, for an error message."""
        return "\n".join(self.lines[-n:])

    def stderr_text(self) -> str:
        """What the child wrote to its stderr file (``stderr=PATH``) so far."""
        if self.stderr_path is None:
            return ""
        if self._stderr_file is not None and not self._stderr_file.closed:
            self._stderr_file.flush()
        return self.stderr_path.read_text(errors="replace")

    # ------------------------------------------------------------------------------------------------- input
    def send_line(self, text: str) -> bool:
        """One line to the child's stdin pipe (its orders); False when the child is gone."""
        try:
            self.proc.stdin.write(text + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError, AttributeError):
            return False
        return True

    def close_input(self) -> None:
        """Close the stdin pipe: the end of the orders, or of the lifeline."""
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()

    # -------------------------------------------------------------------------------------------------- stop
    def stop_wait_s(self, default_s: float) -> float:
        """How long `stop_all` waits for this child before SIGKILL: its `stop_timeout_s`, else `default_s`."""
        return default_s if self.stop_timeout_s is None else self.stop_timeout_s

    def send_signal(self, sig: int = signal.SIGTERM) -> None:
        """Send `sig` to the child's PID, unless it has already ended (and been reaped)."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    def wait(self, timeout_s: float | None = None) -> int | None:
        """The exit code once the child ends, or None when it is still running after `timeout_s`."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> int:
        """SIGKILL, and its exit code (the pipes stay open: `stop` releases them)."""
        self.send_signal(signal.SIGKILL)
        return self.proc.wait(KILL_WAIT_S)

    def reap(self, timeout_s: float = 10.0) -> int:
        """Wait for the child to end (SIGKILL after `timeout_s`), release its pipes; returns its exit code."""
        if self.wait(timeout_s) is None:
            self.kill()
        self.close_input()
        if self._reader is not None:
            self._reader.join(READER_JOIN_S)
            if not self._reader.is_alive() and self.proc.stdout is not None:
                self.proc.stdout.close()
            if not self._reader.is_alive() and self.proc.stderr is not None:
                self.proc.stderr.close()
        if self._stderr_file is not None:
            self._stderr_file.close()
        return self.proc.returncode

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """`sig`, then SIGKILL if it has not ended after `timeout_s`; returns its exit code."""
        self.send_signal(sig)
        return self.reap(timeout_s)


def start(name: str, argv: list[str], *, env: dict | None = None, lifeline: bool = True, stdout=LINES,
          stderr=STDOUT, on_line: Callable[[str], None] | None = None, max_lines: int = 2000,
          new_session: bool = True) -> Child:
    """Start `argv` as `name`.

    ``stdout``: LINES (read into `Child.lines`), a file object, or DEVNULL. ``stderr``: STDOUT (merged), LINES
    (read into `Child.lines` when stdout is not), a path (a file written here, read with `stderr_text`) or
    DEVNULL. ``new_session``: a Ctrl-C in the terminal reaches this process only, which stops the child itself.
    """
    if stdout == LINES and stderr == LINES:
        raise ValueError("one stream into Child.lines: merge stderr with stderr=STDOUT")
    stderr_path = stderr_file = None
    if isinstance(stderr, (str, Path)) and stderr != LINES:
        stderr_path = Path(stderr)
        stderr_file = open(stderr_path, "w+")  # noqa: SIM115 (closed by Child.reap)
    try:
        proc = subprocess.Popen(argv, stdin=subprocess.PIPE if lifeline else DEVNULL,
                                stdout=subprocess.PIPE if stdout == LINES else stdout,
                                stderr=stderr_file or (subprocess.PIPE if stderr == LINES else stderr),
                                text=True, errors="replace", env=env, start_new_session=new_session)
    except BaseException:
        if stderr_file is not None:
            stderr_file.close()
        raise
    stream = proc.stdout if stdout == LINES else proc.stderr if stderr == LINES else None
    return Child(name, proc, stream, max_lines=max_lines, on_line=on_line, stderr_path=stderr_path,
                 stderr_file=stderr_file)


def stop_all(children: Iterable[Child], sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> list[Child]:
    """`sig` to every child, newest (last) first, then wait for each (SIGKILL after its `stop_timeout_s`, else
    `timeout_s`); returns those that had to be killed."""
    newest_first = list(children)[::-1]
    for child in newest_first:
        child.send_signal(sig)
    killed = []
    for child in newest_first:
        if child.wait(child.stop_wait_s(timeout_s)) is None:
            killed.append(child)
        child.reap(0)
    return killed


class Supervisor:
    """The children one owner starts, stopped by PID, newest first, however the owner's work ends."""

    def __init__(self):
        self.children: list[Child] = []

    def start(self, name: str, argv: list[str], **kwargs) -> Child:
        """`start` (same options), remembered for `stop_all`."""
        child = start(name, argv, **kwargs)
        self.children.append(child)
        return child

    def stop_all(self, timeout_s: float = 15.0) -> None:
        stop_all(self.children, timeout_s=timeout_s)
        self.children.clear()


# ---------------------------------------------------------------------------------------------------- ports
class PortError(OSError):
    """No free loopback port (range) was found."""


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the kernel's pick), for a child to listen on."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_range(n: int, *, attempts: int = 200) -> int:
    """A base port with `n` consecutive ports free on 127.0.0.1 (each checked by binding it), such as a base
    for ``HIL_ZENOH_BASE_PORT``."""
    rng = random.Random()
    for _ in range(attempts):
        base = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for port in range(base, base + n):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise PortError(f"no {n} consecutive free loopback ports found")


__all__ = ["DEVNULL", "LINES", "STDOUT", "Child", "PortError", "Supervisor", "free_port", "free_port_range",
           "module_argv", "start", "stop_all"]
