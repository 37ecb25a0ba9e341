"""`hil export --format mf4`: one ASAM MDF 4 file with the bus log, the decoded messages and the calibration log.

Channel groups, all on one time base (seconds from the file's start time, the first exported message's):

* **The bus log**: python-can's ``CAN_DataFrame`` / ``CAN_ErrorFrame`` / ``CAN_RemoteFrame`` groups (MDF bus
  logging, ``can.MF4Writer``), every ``/can/raw`` frame with its bus timestamp; ``can.MF4Reader`` reads it back
  frame for frame and skips the other groups.
* **One group per decoded DBC message** (named after it, CAN-ID order): the ``/can/<MESSAGE>`` topics as the
  table formats take them (``hil.recording.export``: the recording's own DBC, its E2E-protected messages, the
  recorder's decoded values), one sample per recorded message at its bus time. A channel per signal, named
  ``MESSAGE.Signal`` as the table columns: the DBC unit and comment; float64, or the smallest integer type that
  holds the signal's raw range for a signal with integral scale and offset; where the DBC has value
  descriptions, those as the channel's value-to-text conversion (MDF's ``TABX``, on the physical value). A
  value the recorder could not decode (null) is an invalid sample (MDF invalidation bit). ``--e2e`` adds
  ``MESSAGE.e2e``, the recorder's verdict as a number with its text.
* **The calibration log** (``calibration``), when the recording holds changes: one sample per applied change
  at its log time, ``calibration.parameter``, ``.old``, ``.new``, ``.page``, ``.source``, ``.op``,
  ``.version``, ``.cycle`` (``hil.telemetry.payloads.CalibChange``). A channel group rather than MDF events:
  an event (EVBLOCK) carries a name and a comment, so old and new would be text; as channels they stay numbers,
  read by any MDF reader's channel API and plotted beside the signals. ``--start``/``--end`` apply, ``--topic``
  does not (it selects messages).

**Where asammdf lives.** python-can imports ``can.io.mf4`` on every ``import can``, and that module imports
asammdf (and with it pandas) wherever asammdf is importable: 0.5-1 s more for every service, test process and
CLI call (README, "MF4 for MDF tools"). So ``./dev test`` installs the ``mf4`` extra (pyproject.toml) *beside*
the venv, with ``pip install --prefix <venv>/hil-mf4``: pip puts there only what the venv lacks (asammdf,
canmatrix, lxml, numexpr, ...), the venv's own site-packages stay as they were, and ``import can`` finds no
asammdf.
``load_asammdf`` is the only place that puts that prefix on ``sys.path`` (last, so nothing of the venv is
shadowed), imports asammdf and has python-can look for it again (it looked once, at ``import can``). An asammdf
installed into the venv itself (``pip install 'hil4ws[mf4]'``) works too, at the start-up cost above.
"""

from __future__ import annotations

import importlib
import os
import sys
import sysconfig
from collections import Counter
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path

import can
import can.io.mf4 as can_mf4
import numpy as np

from hil.recording import format as F
from hil.recording.reader import RecordedMessage

ASAMMDF = "asammdf>=8,<9"  # the `mf4` extra of pyproject.toml (a test keeps them equal)
PREFIX = Path(sys.prefix) / "hil-mf4"
CALIBRATION_GROUP = "calibration"
CALIBRATION_TEXT = ("parameter", "page", "source", "op")
CALIBRATION_NUMBERS = (("old", np.float64), ("new", np.float64), ("version", np.int64), ("cycle", np.int64))
UNKNOWN_VERDICT = 255


def site_dirs(prefix: Path = PREFIX) -> list[str]:
    """Where ``pip install --prefix PREFIX`` puts packages for this interpreter."""
    paths = sysconfig.get_paths(vars={"base": str(prefix), "platbase": str(prefix)})
    return list(dict.fromkeys((paths["purelib"], paths["platlib"])))


def load_asammdf() -> str:
    """Make asammdf importable for python-can's MF4 writer and reader: "" once it is, else why not (one line)."""
    if can_mf4.asammdf is not None:
        return ""
    for path in site_dirs():
        if os.path.isdir(path) and path not in sys.path:
            sys.path.append(path)
    try:
        import asammdf  # noqa: F401  # why: only the mf4 export loads asammdf (and pandas), from beside the venv
    except ImportError as exc:
        return (f"--format mf4 needs asammdf, which is not installed ({exc}): pip install --prefix {PREFIX} "
                f"'{ASAMMDF}' (what ./dev test does: beside the venv, so that `import can` does not load it)")
    importlib.reload(can_mf4)  # python-can looked for asammdf once, at `import can`
    return ""


class BusLog(can.MF4Writer):
    """``can.MF4Writer`` starting at ``start_ns`` (python-can would write the export's time), with data frames
    added in batches (its per-frame path costs ~80 µs a frame, slower than 15x real time)."""

    BATCH = 8192

    def __init__(self, file, start_ns: int):
        super().__init__(file)
        self.start_ns = start_ns - start_ns % 1000  # MDF header times go through a datetime: whole µs
        start_s = self.start_ns / 1e9
        self._mdf.header.start_time = datetime.fromtimestamp(self.start_ns // 1000 / 1e6, tz=UTC)
        self._start_time = self.last_timestamp = start_s
        self._batch: list[tuple[int, int, bool, int, bytes, int]] = []

    @property
    def mdf(self):
        """The ``asammdf.MDF`` the writer saves when it stops: the decoded groups go into it too."""
        return self._mdf

    @staticmethod
    def batches(frame: F.RawFrame) -> bool:
        """Whether ``add`` takes the frame: a classic data frame (the rest goes through ``on_message_received``)."""
        return not (frame.is_error or frame.is_rtr or len(frame.data) > 8)

    def add(self, ts_ns: int, frame: F.RawFrame, channel: int) -> None:
        self._batch.append((ts_ns, frame.id, frame.is_extended, frame.dlc, frame.data, channel))
        if len(self._batch) >= self.BATCH:
            self._flush_batch()

    def on_message_received(self, msg: can.Message) -> None:
        self._flush_batch()  # the frames of group 0 stay in bus order
        super().on_message_received(msg)

    def _flush_batch(self) -> None:
        if not self._batch:
            return
        batch, self._batch = self._batch, []
        n = len(batch)
        ts, ids, ide, dlc, data, chan = zip(*batch, strict=True)
        rows = np.zeros(n, dtype=can_mf4.STD_DTYPE)
        rows["CAN_DataFrame.BusChannel"] = chan
        rows["CAN_DataFrame.ID"] = ids
        rows["CAN_DataFrame.IDE"] = ide
        rows["CAN_DataFrame.DLC"] = [len(d) if c is None else c for c, d in zip(dlc, data, strict=True)]
        rows["CAN_DataFrame.DataLength"] = [len(d) for d in data]
        rows["CAN_DataFrame.DataBytes"] = np.frombuffer(b"".join(d.ljust(64, b"\0") for d in data),
                                                        dtype=np.uint8).reshape(n, 64)
        rel = (np.array(ts, dtype=np.int64) - self.start_ns) / 1e9
        self._mdf.extend(0, [(rel, None), (rows, None)])
        self.last_timestamp = max(self.last_timestamp, ts[-1] / 1e9)

    def stop(self) -> None:
        self._flush_batch()
        super().stop()


# --- decoded messages ---------------------------------------------------------------------------------------


def signal_dtype(sig) -> np.dtype:
    """A cantools signal's sample type: float64, or for integral scale and offset the smallest integer type
    holding every value its bits decode to."""
    scale, offset = float(sig.scale), float(sig.offset)
    if sig.is_float or not (scale.is_integer() and offset.is_integer()):
        return np.dtype(np.float64)
    lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
    return np.result_type(*(np.min_scalar_type(int(raw * scale + offset)) for raw in (lo, hi)))


def value_text(sig) -> dict | None:
    """A cantools signal's value descriptions as an asammdf value-to-text conversion of its physical value."""
    if not sig.choices:
        return None
    conv: dict = {}
    for k, (raw, text) in enumerate(sorted(sig.choices.items())):
        conv[f"val_{k}"] = raw * sig.scale + sig.offset
        conv[f"text_{k}"] = str(getattr(text, "name", text))
    conv["default_addr"] = ""
    return conv


_VERDICT = {v: i for i, v in enumerate(F.E2E_VERDICTS)}
_VERDICT_TEXT = {**{f"val_{i}": i for i in range(len(F.E2E_VERDICTS))},
                 **{f"text_{i}": v for i, v in enumerate(F.E2E_VERDICTS)}, "default_addr": "unknown"}


def _samples(values: list, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """Samples and invalidation bits: a null (a value the recorder could not decode) is an invalid sample."""
    if dtype.kind == "f":
        arr = np.array(values, dtype=dtype)  # None -> NaN; recorded numbers are finite (JSON has no NaN)
        return arr, np.isnan(arr)
    invalid = np.fromiter((v is None for v in values), dtype=bool, count=len(values))
    if invalid.any():
        values = [0 if v is None else v for v in values]
    return np.array(values, dtype=dtype), invalid


class _Group:
    """One message's pending samples."""

    def __init__(self, spec, message, e2e: bool):
        self.spec = spec
        self.signals = [message.get_signal_by_name(s.name) for s in spec.signals]
        self.names = [s.name for s in spec.signals]
        self.dtypes = [signal_dtype(s) for s in self.signals]
        self.comment = message.comment or f"{spec.name} (0x{spec.frame_id:03X})"
        self.e2e = e2e
        self.times: list[int] = []
        self.values: list[list] = [[] for _ in self.names]
        self.verdicts: list = []
        self.count = 0

    def empty(self) -> list:
        from asammdf import Signal  # why: asammdf only once load_asammdf found it

        none = np.zeros(0, dtype=bool)
        out = [Signal(np.zeros(0, dtype=dt), np.zeros(0), name=f"{self.spec.name}.{s.name}", unit=s.unit or "",
                      comment=s.comment or "", conversion=value_text(s), invalidation_bits=none)
               for s, dt in zip(self.signals, self.dtypes, strict=True)]
        if self.e2e:
            out.append(Signal(np.zeros(0, dtype=np.uint8), np.zeros(0), name=f"{self.spec.name}.e2e",
                              comment="the recorder's E2E verdict on the frame", conversion=dict(_VERDICT_TEXT),
                              invalidation_bits=none))
        return out

    def add(self, ts_ns: int, doc: dict) -> int:
        self.times.append(ts_ns)
        get = doc.get
        for name, col in zip(self.names, self.values, strict=True):
            col.append(get(name))
        if self.e2e:
            self.verdicts.append(get("e2e"))
        return len(self.times)

    def take(self, start_ns: int) -> list[tuple[np.ndarray, np.ndarray | None]]:
        n = len(self.times)
        parts: list[tuple[np.ndarray, np.ndarray | None]] = [
            ((np.array(self.times, dtype=np.int64) - start_ns) / 1e9, None)]
        parts += [_samples(col, dt) for col, dt in zip(self.values, self.dtypes, strict=True)]
        if self.e2e:
            verdicts = np.array([_VERDICT.get(v, UNKNOWN_VERDICT) for v in self.verdicts], dtype=np.uint8)
            parts.append((verdicts, np.array([v is None for v in self.verdicts], dtype=bool)))
        self.count += n
        self.times, self.values, self.verdicts = [], [[] for _ in self.names], []
        return parts


class _Messages:
    """The decoded messages, one channel group each in the bus log's MDF, written in batches."""

    BATCH = 8192

    def __init__(self, specs: Iterable, db, e2e: bool):
        self._groups = [_Group(spec, db.get_message_by_name(spec.name), e2e) for spec in specs]
        self._index: list[int] | None = None

    def add(self, i: int, ts_ns: int, doc: dict) -> bool:
        """Message ``i`` (of ``specs``) at bus time ``ts_ns``, its JSON object; True: time to flush."""
        return self._groups[i].add(ts_ns, doc) >= self.BATCH

    def flush(self, log: BusLog) -> None:
        mdf = log.mdf
        if self._index is None:
            self._index = [mdf.append(g.empty(), acq_name=g.spec.name, comment=g.comment) for g in self._groups]
        for index, g in zip(self._index, self._groups, strict=True):
            if g.times:
                mdf.extend(index, g.take(log.start_ns))

    @property
    def samples(self) -> int:
        return sum(g.count + len(g.times) for g in self._groups)

    def __len__(self) -> int:
        return len(self._groups)


class _CalibrationLog:
    """The ``/calibration/log`` changes, written as one channel group when the pass is over (they are few)."""

    def __init__(self):
        self.times: list[int] = []
        self.changes: list[dict] = []

    def add(self, log_ns: int, change: dict) -> None:
        self.times.append(log_ns)
        self.changes.append(change)

    def write(self, log: BusLog) -> None:
        if not self.changes:
            return
        from asammdf import Signal  # why: asammdf only once load_asammdf found it

        t = (np.array(self.times, dtype=np.int64) - log.start_ns) / 1e9
        signals = [Signal(np.array([str(c.get(k) or "").encode() for c in self.changes]), t,
                          name=f"{CALIBRATION_GROUP}.{k}", encoding="utf-8") for k in CALIBRATION_TEXT]
        for k, dtype in CALIBRATION_NUMBERS:
            samples, invalid = _samples([c.get(k) for c in self.changes], np.dtype(dtype))
            signals.append(Signal(samples, t, name=f"{CALIBRATION_GROUP}.{k}", invalidation_bits=invalid))
        log.mdf.append(signals, acq_name=CALIBRATION_GROUP,
                       comment=f"the recording's {F.CALIBRATION_TOPIC}: every applied parameter change")

    def __len__(self) -> int:
        return len(self.changes)


class Decoded:
    """What the MF4 export writes besides the bus log: the decoded messages ``specs`` (their ``/can/<MESSAGE>``
    records read by ``F.frame_values``, as the tables read them; cantools messages from ``db``) and the
    calibration log. ``open_log(start_ns)`` gives the bus log, opening it at the first exported message;
    ``known``: all the DBC's decoded messages (one left out by ``--topic`` is not unknown)."""

    def __init__(self, specs: list, known: Iterable, db, *, e2e: bool, open_log: Callable[[int], BusLog]):
        self._index = {F.frame_topic(s.name): i for i, s in enumerate(specs)}
        self._known = {F.frame_topic(s.name) for s in known}
        self._messages = _Messages(specs, db, e2e)
        self._calibration = _CalibrationLog()
        self._open = open_log
        self.unknown: Counter = Counter()
        self.bad = 0

    def add(self, m: RecordedMessage) -> None:
        topic = m.topic
        if (i := self._index.get(topic)) is not None:
            if (got := F.frame_values(m.data, m.log_time_ns)) is None:
                self.bad += 1
                return
            log = self._open(got[0])
            if self._messages.add(i, *got):
                self._messages.flush(log)
        elif topic == F.CALIBRATION_TOPIC:
            if (change := F.json_object(m.data)) is None:
                self.bad += 1
            else:
                self._open(m.log_time_ns)
                self._calibration.add(m.log_time_ns, change)
        elif topic not in self._known:
            self.unknown[topic] += 1

    def write(self, log: BusLog) -> None:
        """Into ``log``'s MDF before it is saved: what is left of the messages, and the calibration log."""
        self._messages.flush(log)
        self._calibration.write(log)

    def counts(self) -> dict:
        return {"messages": len(self._messages), "samples": self._messages.samples,
                "calibration": len(self._calibration)}
