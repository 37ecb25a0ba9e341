"""The campaign's faults: what each does, where, and in which modes; the specified reaction bounds."""

from __future__ import annotations

from dataclasses import dataclass

DETECT_WITHIN = 2
SAFE_WITHIN = 3
RECOVER_WITHIN = 10
ONSET, CLEAR = 100, 150          # bus fault window, plant cycles
CYCLES = 260                     # plant cycles of a bus-fault run
PROCESS_CYCLES = 450             # plant cycles of a process-fault run (a restart takes 1-2 s)
KILL_AT = 100


@dataclass(frozen=True)
class Case:
    name: str
    kind: str                                  # bus | process | wire | service | file
    what: str                                  # one line for the table
    specs: tuple[str, ...] = ()                # bus, wire: hil inject specs
    receiver: str = "controller"               # bus: the service behind the proxy
    sides: tuple[str, ...] = ("controller",)   # who must react ("" for none: no false alarm allowed)
    modes: tuple[str, ...] = ("lockstep", "realtime")
    argv: tuple[str, ...] = ()                 # file: the command (after `python -m`)
    window: tuple[int, int] = (ONSET, CLEAR)
    backend: str = "local"                     # the bus: the local bus, or the loopback hub (python-can-remote)
    max_block_bits: int | None = None          # wire: the longest a contract frame may wait behind the fault's frames


def _w(spec: str, window=(ONSET, CLEAR)) -> str:
    return f"{spec}@{window[0]}c-{window[1]}c"


BUS_CASES = [
    Case("drop-50pct", "bus", "VEH_MOTION_1: 50 % of frames lost", (_w("drop:VEH_MOTION_1:50%"),)),
    Case("drop-all", "bus", "STEER_FB: every frame lost", (_w("drop:STEER_FB:100%"),)),
    Case("delay-50ms", "bus", "VEH_MOTION_1 delayed 50 ms", (_w("delay:VEH_MOTION_1:50ms"),)),
    Case("crc", "bus", "VEH_MOTION_2: wrong CRC", (_w("crc:VEH_MOTION_2"),)),
    Case("counter-freeze", "bus", "WHEEL_SPEEDS: alive counter frozen", (_w("freeze:WHEEL_SPEEDS"),)),
    Case("counter-skip", "bus", "DRIVER_INPUT: alive counter +2 per frame", (_w("skip:DRIVER_INPUT:2"),)),
    Case("wrong-dlc", "bus", "TORQUE_FB: DLC 7", (_w("dlc:TORQUE_FB:7"),)),
    Case("value-nan", "bus", "VehSpeed = NaN pattern (0x8000), valid E2E", (_w("value:VEH_MOTION_1.VehSpeed:nan"),)),
    Case("value-inf", "bus", "YawRate = +Inf pattern (field max), valid E2E", (_w("value:VEH_MOTION_2.YawRate:inf"),)),
    Case("value-neg-inf", "bus", "LatAccel = -Inf pattern (field min), valid E2E",
         (_w("value:VEH_MOTION_1.LatAccel:-inf"),)),
    Case("value-out-of-range", "bus", "SteerWheelAngle one step past its DBC range",
         (_w("value:DRIVER_INPUT.SteerWheelAngle:oor"),)),
    # Lockstep: the controller's only clock is the plant's frames; without them no time passes for it.
    Case("sensor-silence", "bus", "every plant frame lost", (_w("silence:sensors"),), modes=("realtime",)),
    Case("unknown-ids", "bus", "IDs 0x555, 0x6A0 at 1 kHz (not in the DBC)", (_w("unknown:0x555,0x6A0:1000hz"),),
         sides=()),
    Case("babble", "bus", "babbling node at 0x000, 5 kHz", (_w("babble:5000hz"),), sides=()),
    Case("command-crc", "bus", "TORQUE_CMD: wrong CRC", (_w("crc:TORQUE_CMD"),), receiver="plant", sides=("plant",)),
    Case("command-drop", "bus", "STEER_CMD: every frame lost", (_w("drop:STEER_CMD:100%"),), receiver="plant",
         sides=("plant",)),
    Case("command-value-oor", "bus", "TrqCmd_FL one step past its DBC range, valid E2E",
         (_w("value:TORQUE_CMD.TrqCmd_FL:oor"),), receiver="plant", sides=("plant",)),
    # Without CTRL_STATUS a lockstep plant waits its 1 s reply timeout per cycle: a short window.
    Case("command-silence", "bus", "every controller frame lost (6 cycles)", (_w("silence:commands", (100, 106)),),
         receiver="plant", sides=("plant",), window=(100, 106)),
]
PROCESS_CASES = [
    Case("kill-controller", "process", "controller SIGKILLed, restarted", sides=("plant",)),
    Case("kill-plant", "process", "plant SIGKILLed, restarted", sides=("controller",), modes=("realtime",)),
    # Lockstep: without the broker no plant frame arrives, and no time passes for the controller (as for the plant).
    Case("restart-broker", "process", "local bus broker SIGKILLed, restarted", sides=("controller", "plant"),
         modes=("realtime",)),
    Case("restart-hub", "process", "loopback hub (python-can-remote) SIGKILLed, restarted",
         sides=("controller", "plant"), modes=("realtime",), backend="hub"),
]
RESTARTS = ("restart-broker", "restart-hub")
# On the wire of a timed local bus at 500 kbit/s (rig.campaign.wire): the broker's bus model carries the fault out.
# Real time only: a lockstep run's bus is instant (bit rate 0), without a wire.
MAX_FRAME_BITS = 135    # the longest classic frame: 8 data bytes, worst-case stuffing, intermission (can-utils)
_RT = ("realtime",)


def _mid(spec: str, window=(ONSET, CLEAR), *, end: bool = True) -> str:
    """A wire fault's window from mid-cycle to mid-cycle: its onset falls between the plant's frames and the
    controller's answers of one cycle and the next plant's, so the first cycle it can hit is unambiguous."""
    return f"{spec}@{window[0]}.5c" + (f"-{window[1]}.5c" if end else "")


WIRE_CASES = [
    # A third of the attempts fail: each costs the sender 8 (and a good one takes 1 off), 7 frames a cycle keep
    # its TEC low; every frame gets through on a later attempt, so nothing is lost and nobody may react.
    Case("bit-errors", "wire", "VEH_MOTION_1: a bit error in 1/3 of its transmissions (error frame, retransmitted)",
         (_mid("biterr:VEH_MOTION_1:33%"),), sides=(), modes=_RT),
    Case("busoff-controller", "wire", "the controller's node driven bus-off (restarts after 100 ms)",
         (_mid("busoff:controller", end=False),), receiver="plant", sides=("plant",), modes=_RT,
         window=(100, 111)),
    Case("busoff-plant", "wire", "the plant's node driven bus-off (restarts after 100 ms)",
         (_mid("busoff:plant", end=False),),
         sides=("controller",), modes=_RT, window=(100, 111)),
    Case("stuck-dominant", "wire", "the bus stuck dominant for 100 ms", (_mid("stuck", (100, 110)),),
         sides=("controller", "plant"), modes=_RT, window=(100, 110)),
    Case("saturate-0x050", "wire", "a babbler at 0x050 (above every contract ID) holds the bus for 0.5 s",
         (_mid("saturate:0x050"),), sides=("controller", "plant"), modes=_RT),
    # Below every contract ID: a contract frame waits at most for the one babbler frame on the wire.
    Case("saturate-0x7F0", "wire", "a babbler at 0x7F0 (below every contract ID) for 0.5 s",
         (_mid("saturate:0x7F0"),),
         sides=(), modes=_RT, max_block_bits=MAX_FRAME_BITS),
]   # the bus itself goes away: nothing can be seen on it meanwhile
# The services around the loop (rig.campaign.services): none of these may touch the loop.
SERVICE_CASES = [
    Case("recorder-disk-full", "service", "the recorder's file system fills up (a 64 kB tmpfs)", sides=()),
    # Telemetry re-linking is a matter of wall-clock time; a lockstep run is over before a new peer is up.
    Case("restart-zenoh-peer", "service", "the recorder, a Zenoh peer with telemetry, SIGKILLed and restarted",
         sides=(), modes=("realtime",)),
    Case("calibration-malformed", "service", "malformed calibration requests on the live plane (not MessagePack, "
         "wrong types, unknown names, NaN, out of range, 3 MB, paths outside)", sides=()),
]


def file_cases() -> list[Case]:
    """The malformed files at start-up: each command must end with a message and exit code 2."""
    return [
        Case("bad-params-json", "file", "--params-file: not JSON", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_json}", "--cycles", "1")),
        Case("bad-params-types", "file", "--params-file: a string where a number goes", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_types}", "--cycles", "1")),
        Case("bad-params-unknown", "file", "--params-file: unknown parameter names", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_unknown}", "--cycles", "1")),
        Case("bad-params-huge", "file", "--params-file: 20 MB of parameters", modes=("startup",),
             argv=("controller_svc", "--params-file", "{bad_huge}", "--cycles", "1")),
        Case("bad-zenoh-config", "file", "--zenoh-config: not JSON5", modes=("startup",),
             argv=("controller_svc", "--telemetry", "--zenoh-config", "{bad_json}", "--cycles", "1")),
        Case("bad-dbc", "file", "HIL_DBC: a malformed DBC", modes=("startup",),
             argv=("controller_svc", "--cycles", "1")),
        Case("bad-mcap-replay", "file", "hil replay --to controller on a truncated MCAP", modes=("startup",),
             argv=("hil_cli", "replay", "{bad_mcap}", "--to", "controller")),
        Case("bad-mcap-info", "file", "hil mcap info on garbage", modes=("startup",),
             argv=("hil_cli", "mcap", "info", "{garbage}")),
    ]


ALL_CASES = BUS_CASES + PROCESS_CASES + WIRE_CASES + SERVICE_CASES + file_cases()
NAMES = [c.name for c in ALL_CASES]


def plan(only, mode: str) -> list[tuple[Case, str]]:
    """(case, mode) pairs to run: `only` these names (all when empty), in `mode` (lockstep, realtime or both)."""
    modes = ("lockstep", "realtime") if mode == "both" else (mode,)
    out = []
    for case in ALL_CASES:
        if only and case.name not in only:
            continue
        for m in (("startup",) if case.kind == "file" else modes):
            if m in case.modes or case.kind == "file":
                out.append((case, m))
    return out
