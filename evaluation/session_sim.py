"""A recorded session without processes: the in-process closed loop written as the recorder writes the stack.

`record_in_process` runs one manoeuvre exactly as `evaluation.runner.run_in_process` does (same frames, same
codec, bit for bit the lockstep trajectory) and writes what a recorder attached to that bus and mesh would
see: every frame on ``/can/raw`` and ``/can/<MESSAGE>`` (through the recorder's own channel writers), one plant
and one controller state per cycle, the RunInfo, the calibration log of the changes it is told to make, and
both parameter pages as the attachment. Time is virtual: cycle k's plant frames at ``start_ns + k*10 ms``
(+20 µs apart), the controller's answer 1 ms later. Used for the golden replay data under ``tests/data``
(``scripts/make_golden_recording.py``) and for tests that need a recording of a known run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from controller_svc.node import ControllerNode, CycleLog
from controller_svc.params.store import CommitResult
from evaluation.runner import RunConfig, RunResult, finish, make_controller, make_plant, start_plant
from hil.contract import VEHICLE_DBC, load_codec
from hil.recording import format as F
from hil.recording.recorder import FrameChannels, TelemetryChannels
from hil.recording.writer import SessionWriter, WriterOptions
from hil.telemetry import payloads as p
from hil.telemetry.topics import CALIB_LOG, CONTROLLER_STATE, PLANT_STATE, RUN_INFO
from plant_svc.node import PlantNode
from plant_svc.telemetry import plant_state

CYCLE_NS = 10_000_000
FRAME_GAP_NS = 20_000
ANSWER_DELAY_NS = 1_000_000
DEFAULT_START_NS = 1_798_761_600_000_000_000  # 2027-01-01T00:00:00Z: fixed, so the file is reproducible


@dataclass(frozen=True)
class CalibrationStep:
    """Stage ``value`` for ``name`` before cycle ``cycle`` (the controller commits it at that cycle's start)."""

    cycle: int
    name: str
    value: float | int
    source: str = "dashboard"


def record_in_process(config: RunConfig, directory: str | Path, *, changes: tuple[CalibrationStep, ...] = (),
                      max_cycles: int | None = None, start_ns: int = DEFAULT_START_NS, prefix: str = "session",
                      metadata: dict[str, str] | None = None) -> tuple[Path, RunResult]:
    """Run ``config`` in process and record it; returns the finished file and the run's result."""
    codec_p, codec_c = load_codec(), load_codec()
    plant_node = PlantNode(make_plant(config), codec_p)
    controller, store = make_controller(config)
    ctrl_node = ControllerNode(controller, codec_c, store, perf_ns=lambda: 0)
    start_plant(plant_node, config)
    clock = [start_ns]
    writer = SessionWriter(
        WriterOptions(directory=Path(directory), prefix=prefix),
        metadata={F.METADATA_NAME: {"software": "hil4ws", "bus_backend": "in-process", "channel": "in-process",
                                    "manoeuvre": config.manoeuvre, "strategy": config.strategy,
                                    **(metadata or {})}},
        attachments=[(F.DBC_ATTACHMENT, "text/x-dbc", Path(VEHICLE_DBC).read_bytes())],
        clock_ns=lambda: clock[0])
    path = writer.open()
    writer.add_attachment(F.PARAMS_ATTACHMENT, "application/json", F.params_attachment(
        version=store.version, working=store.values("working"), reference=store.values("reference"),
        specs=[{"index": s.index, "name": s.name, "unit": s.unit, "min": s.min, "max": s.max, "default": s.default}
               for s in store.specs()]))
    frames = FrameChannels(load_codec(), "in-process")
    telemetry = TelemetryChannels()
    telemetry.write(writer, RUN_INFO, RUN_INFO.key, p.RunInfo(
        timestamp_ns=start_ns, run_id=1, manoeuvre=config.manoeuvre, speed_mps=config.entry_speed_mps,
        mu=float(plant_node.plant.mu), seed=config.seed, noise=config.noise, mu_est_bias=config.mu_est_bias,
        mass_kg=config.mass_kg or 0.0), start_ns)

    pending = {c.cycle: [] for c in changes}
    for c in changes:
        pending[c.cycle].append(c)

    def on_commit(result: CommitResult, cycle: int) -> None:
        for ch in result.changes:
            telemetry.write(writer, CALIB_LOG, CALIB_LOG.key, p.CalibChange(
                timestamp_ns=clock[0], parameter=ch.name, old=ch.old, new=ch.new, page="working", source=ch.source,
                version=result.version, cycle=cycle, op=ch.op), clock[0])

    ctrl_node.on_commit = on_commit
    clog = CycleLog()
    while True:
        k = plant_node.cycle
        t_cycle = start_ns + k * CYCLE_NS
        for c in pending.pop(k, ()):
            store.stage(c.name, c.value, source=c.source)
        answer = []
        for i, (frame_id, data) in enumerate(plant_node.sensor_frames()):
            clock[0] = t_cycle + i * FRAME_GAP_NS
            frames.write(writer, frame_id, data, clock[0])
            out = ctrl_node.on_frame(frame_id, data, 0)
            if out:
                answer = out
        clock[0] = t_cycle + ANSWER_DELAY_NS // 2
        telemetry.write(writer, PLANT_STATE, PLANT_STATE.key, plant_state(plant_node, clock[0]), clock[0])
        rec = ctrl_node.last
        clog.add(rec)
        for i, (frame_id, data) in enumerate(answer):
            clock[0] = t_cycle + ANSWER_DELAY_NS + i * FRAME_GAP_NS
            frames.write(writer, frame_id, data, clock[0])
        telemetry.write(writer, CONTROLLER_STATE, CONTROLLER_STATE.key, p.controller_state_from(
            rec.telemetry, timestamp_ns=clock[0], cycle=rec.cycle, param_version=rec.param_version,
            compute_time_us=rec.compute_us, steer_cmd_rad=rec.commands.steer_rad,
            torque_cmd_nm=rec.commands.torque_nm), clock[0])
        if plant_node.finished or (max_cycles is not None and k + 1 >= max_cycles):
            break
        for frame_id, data in answer:
            plant_node.on_frame(frame_id, data, 0)
        plant_node.advance()
    writer.close()
    return path, finish(config, plant_node, clog.arrays())
