"""The controller service's real-time deadline timer on a scripted bus and a fake clock: a dead plant degrades
within three cycles; a stall of the controller's own process produces one deadline cycle, not a burst."""

from __future__ import annotations

import contextlib

import can

from controller_svc.core.controller import Controller
from controller_svc.node import ControllerNode
from controller_svc.service import CYCLE_NS, ControllerService
from hil.clock import FakeClock
from hil.contract import load_codec
from hil.core.types import CtrlMode
from plant_svc.core.manoeuvres import get_scenario
from plant_svc.core.plant import Plant
from plant_svc.node import PlantNode

MS = 1_000_000


class ScriptedBus:
    """Frames delivered at scripted times of a FakeClock; `recv` waits on that clock (python-can's `recv`
    contract: a message, or None once `timeout` has passed). A stall entry makes one `recv` call come back that
    much later than asked, with nothing received (the process was not running)."""

    def __init__(self, clock: FakeClock, script: list[tuple[int, object]]):
        self.clock = clock
        self.script = sorted(script, key=lambda e: e[0])
        self.sent: list[tuple[int, can.Message]] = []

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.now_ns(), msg))

    def recv(self, timeout=None):
        if not self.script:
            raise StopIteration  # the script is over: ends the service's loop
        due, what = self.script[0]
        wait = max(0, due - self.clock.now_ns())
        if timeout is not None and wait > timeout * 1e9:
            self.clock.advance_ns(int(timeout * 1e9))
            return None
        self.clock.advance_ns(wait)
        self.script.pop(0)
        if isinstance(what, can.Message):
            return what
        self.clock.advance_ns(what)
        return None


def _plant():
    node = PlantNode(Plant(scenario=get_scenario("hdlc"), seed=3), load_codec())
    node.start(scenario=get_scenario("hdlc"), entry_speed_mps=20.0, noise=False)
    return node


def _cycle_frames(plant: PlantNode, t_ns: int) -> list[tuple[int, can.Message]]:
    return [(t_ns, can.Message(arbitration_id=i, data=d, is_extended_id=False)) for i, d in plant.sensor_frames()]


def _run(script, clock):
    bus = ScriptedBus(clock, script)
    node = ControllerNode(Controller(strategy="proposed"), load_codec())
    modes: list[CtrlMode] = []
    service = ControllerService(bus, node, clock=clock, deadline_ms=15.0,
                                on_cycle=lambda n: modes.append(n.last.telemetry.mode))
    with contextlib.suppress(StopIteration):
        service.run()
    return service, modes


def test_a_dead_plant_degrades_on_the_third_deadline_cycle():
    clock, plant = FakeClock(), _plant()
    script = []
    for k in range(3):
        script += _cycle_frames(plant, k * CYCLE_NS)
        plant.advance()
    script.append((100 * MS, 0))  # then silence until 100 ms
    service, modes = _run(script, clock)
    assert modes[:3] == [CtrlMode.NORMAL] * 3
    # deadlines at 35, 45, 55, ... ms: held, held, degraded, as CONTROL.md says, one per period
    assert modes[3:6] == [CtrlMode.NORMAL, CtrlMode.NORMAL, CtrlMode.DEGRADED]
    assert service.stats.deadline_cycles >= 6 and service.stats.deadline_periods_skipped == 0


def test_a_stall_of_the_controller_itself_gives_one_deadline_cycle_not_a_burst():
    clock, plant = FakeClock(), _plant()
    script = []
    for k in range(3):
        script += _cycle_frames(plant, k * CYCLE_NS)
        plant.advance()
    # After cycle 2 (at 20 ms) the controller's process sleeps 55 ms inside its wait (deadline was 35 ms); the
    # plant, stalled as well, sends its next cycle 2 ms after the controller wakes.
    script.append((20 * MS + 1, 55 * MS))
    script += _cycle_frames(plant, 77 * MS)
    plant.advance()
    script += _cycle_frames(plant, 87 * MS)
    service, modes = _run(script, clock)
    assert service.stats.deadline_cycles == 1
    assert service.stats.deadline_periods_skipped == 4  # 35, 45, 55, 65 ms passed asleep; 75 ms ran
    assert CtrlMode.DEGRADED not in modes
    assert len(modes) == 6  # 3 cycles, 1 held deadline cycle, 2 cycles after the stall
