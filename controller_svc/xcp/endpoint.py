"""The XCP slave on the controller's bus: the edge between ``ControllerService`` and the pure ``XcpSlave``.

The service's receive loop hands over every frame with the XCP command ID (``accepts``), so the contract's
monitor never sees them. They wait in a bounded queue and are answered one at a time, and only while no
other frame is waiting on the bus (the service polls the bus with a zero timeout before each), so a plant
frame is never queued behind XCP work: an XCP command delays a control cycle by at most the one command
being answered when the cycle's last frame arrives. Answers go out on the response ID (0x7E1) with the
packet's own length. DAQ is sampled by ``after_cycle``, called after the cycle's four frames were sent.

The DAQ clock (DAQ timestamps and GET_DAQ_CLOCK): in real time the controller's monotonic clock from the
endpoint's start, in 10 us ticks, each sample stamped when its cycle's frames are out; in lockstep and batch the
simulated time, cycle x 10 ms, so a lockstep recording is deterministic. GET_ID type 4 serves the A2L that
``hil a2l`` writes; SET_REQUEST stores page 0 as ``XCP_STORE_FILE`` in ``--param-dir`` (refused without one).

Everything runs on the service's thread, so the slave, the node's commit and the DAQ sampling never race;
the slave stages writes in the node's ``ParameterStore`` and the node commits them at its next cycle start.
A fresh node (``--batch`` re-arm) brings a fresh store: the slave serves that one from its next command.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from controller_svc.params.store import ParameterStore, parameter_specs, write_params_file
from controller_svc.xcp import DEFAULT_BUDGET_PCT, XCP_CMD_ID, XCP_RES_ID
from controller_svc.xcp.core.a2l import DEFAULT_ASAP2_VERSION, a2l_text
from controller_svc.xcp.core.daq import DaqConfig, frame_bits_worst_case
from controller_svc.xcp.core.memory import MemoryMap
from controller_svc.xcp.core.signals import record_values
from controller_svc.xcp.core.slave import SlaveConfig, XcpSlave
from hil.clock import Clock, MonotonicClock
from hil.core.codec import Codec

log = logging.getLogger("controller_svc.xcp")

CYCLE_NS = 10_000_000
DEFAULT_QUEUE_FRAMES = 512
XCP_STORE_FILE = "xcp_stored.json"


def contract_bits_per_s(codec: Codec) -> float:
    """Worst-case bits per second of the contract's cyclic frames (both directions): the bus the DAQ shares."""
    return sum(frame_bits_worst_case(s.length) * 1e9 / s.cycle_ns
               for s in codec.specs.values() if s.cycle_ns and s.protected)


@dataclass(frozen=True, kw_only=True, slots=True)
class XcpOptions:
    enabled: bool = True
    budget_pct: float = DEFAULT_BUDGET_PCT
    bitrate_bps: int = 500_000
    cmd_id: int = XCP_CMD_ID
    res_id: int = XCP_RES_ID
    queue_frames: int = DEFAULT_QUEUE_FRAMES

    def __post_init__(self):
        if not 0.0 < self.budget_pct <= 100.0:
            raise ValueError(f"--xcp-budget {self.budget_pct} not in (0, 100] percent")
        if not (0 <= self.cmd_id <= 0x7FF and 0 <= self.res_id <= 0x7FF) or self.cmd_id == self.res_id:
            raise ValueError("the XCP CAN IDs must be two different 11-bit identifiers")
        if self.queue_frames < 1:
            raise ValueError("queue_frames must be positive")


def controller_a2l(options: XcpOptions | None = None, asap2_version: str = DEFAULT_ASAP2_VERSION, *,
                   memory: MemoryMap | None = None) -> str:
    """The A2L of the slave that ``options`` configure: ``hil a2l`` writes it, GET_ID type 4 serves it (with the
    endpoint's own ``memory`` map)."""
    opts = options or XcpOptions()
    return a2l_text(memory or MemoryMap(parameter_specs()), can_id_master=opts.cmd_id, can_id_slave=opts.res_id,
                    bitrate_bps=opts.bitrate_bps, asap2_version=asap2_version)


class XcpEndpoint:
    def __init__(self, codec: Codec, options: XcpOptions | None = None, *, clock: Clock | None = None,
                 param_dir: str | Path | None = None):
        """``clock``: the DAQ clock in real time (None: the simulated time); ``param_dir``: where SET_REQUEST
        stores calibration data (None: it is refused)."""
        self.options = options or XcpOptions()
        self.memory = MemoryMap(parameter_specs())
        daq = DaqConfig(bitrate_bps=self.options.bitrate_bps, contract_bits_per_s=contract_bits_per_s(codec),
                        budget_pct=self.options.budget_pct, event_cycle_ns=CYCLE_NS)
        self.clock = clock
        self._t0_ns = clock.now_ns() if clock is not None else 0
        self.param_dir = Path(param_dir) if param_dir is not None else None
        self._spare_store = ParameterStore()    # served when a node has no store: writes reach no controller
        self.slave = XcpSlave(self.memory, self._spare_store, SlaveConfig(daq=daq, cmd_can_id=self.options.cmd_id),
                              measurement=self._measurement,
                              a2l=lambda: controller_a2l(self.options, memory=self.memory).encode(),
                              store_calibration=self._store_calibration if self.param_dir is not None else None,
                              on_reference_change=self._reference_changed)
        self.on_calibration: Callable[[str, dict], None] | None = None   # the calibration log (telemetry's)
        self._queue: deque[bytes] = deque()
        self.dropped = 0
        self._record = None
        self._image: tuple[object, bytes] | None = None

    # --- the service's side ------------------------------------------------------------------------------
    def accepts(self, frame_id: int, is_extended: bool = False) -> bool:
        return frame_id == self.options.cmd_id and not is_extended

    def enqueue(self, data: bytes) -> None:
        if len(self._queue) >= self.options.queue_frames:
            self.dropped += 1       # a flood: XCP on CAN has no flow control, the master's timeout recovers
            return
        self._queue.append(bytes(data))

    @property
    def pending(self) -> bool:
        return bool(self._queue)

    def answer_next(self, node) -> list[tuple[int, bytes]]:
        """Answer the oldest queued command (``node``: the service's current ControllerNode)."""
        if not self._queue:
            return []
        packet = self._queue.popleft()
        self._bind(node)
        errors = self.slave.stats.internal_errors
        out = self.slave.command(packet, self._time_ns(node))
        if self.slave.stats.internal_errors != errors:   # a bug in the slave, answered ERR_GENERIC: say so
            log.error("XCP slave: %s", self.slave.last_refusal)
        return [(self.options.res_id, p) for p in out]

    def after_cycle(self, node) -> list[tuple[int, bytes]]:
        """The cycle's DAQ packets (called once the cycle's frames are sent)."""
        self._record = node.last
        if not self.slave.daq.running or node.last is None:
            return []
        self._bind(node)
        return [(self.options.res_id, p) for p in self.slave.on_event(0, self._time_ns(node))]

    # --- helpers ---------------------------------------------------------------------------------------
    def _bind(self, node) -> None:
        self.slave.bind_store(node.store if node.store is not None else self._spare_store)
        if self._record is None:
            self._record = node.last

    def _time_ns(self, node) -> int:
        """The DAQ clock: the monotonic clock from the start in real time, else cycle x 10 ms of the last cycle."""
        if self.clock is not None:
            return self.clock.now_ns() - self._t0_ns
        return node.last.cycle * CYCLE_NS if node.last is not None else 0

    def _reference_changed(self, changes: dict[str, tuple]) -> None:
        if self.on_calibration is not None:
            self.on_calibration("copy_cal_page", {"changes": changes, "source": self.slave.config.source,
                                                  "version": self.slave.store.version})

    def _store_calibration(self, values: dict[str, float | int]) -> None:
        write_params_file(self.param_dir / XCP_STORE_FILE, values, page="working", version=self.slave.store.version)

    def _measurement(self) -> bytes:
        rec = self._record
        if rec is None:
            return b""
        if self._image is None or self._image[0] is not rec:
            self._image = (rec, self.memory.pack_meas(record_values(rec, self.memory.signals)))
        return self._image[1]


def xcp_from_args(args, codec: Codec) -> XcpEndpoint | None:
    if getattr(args, "no_xcp", False):
        return None
    return XcpEndpoint(codec, XcpOptions(budget_pct=getattr(args, "xcp_budget", DEFAULT_BUDGET_PCT)),
                       clock=None if getattr(args, "lockstep", False) else MonotonicClock(),
                       param_dir=getattr(args, "param_dir", None))
