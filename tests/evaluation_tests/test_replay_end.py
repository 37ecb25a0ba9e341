"""The end of a recording: plant cycles after the controller's last answer (`hil up` stops the controller and a
plant that is behind time still sends what its transmit queue holds) and an answer cut off by the recording's
end are not compared, up to MAX_UNANSWERED_AT_END cycles; more remain a difference in the number of answers."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from evaluation import replay as R
from evaluation.replay import open_loop as OL
from hil.contract import load_codec
from scripts.make_golden_recording import CYCLES
from tests.conftest import ROOT

GOLDEN = Path(ROOT) / "tests" / "data" / "golden_session.mcap"
ANSWER_NAMES = ("STEER_CMD", "TORQUE_CMD", "CTRL_COORD", "CTRL_STATUS")


def _without_last_answers(session: R.Session, n: int, partial: bool) -> R.Session:
    """The session with the controller's last ``n`` answers gone (and, if ``partial``, the CTRL_STATUS of the
    answer before them: an answer the recording cut short)."""
    codec = load_codec()
    ids = {codec.spec(name).frame_id for name in ANSWER_NAMES}
    status = codec.spec("CTRL_STATUS").frame_id
    positions = [k for k, f in enumerate(session.frames) if f[1] in ids]
    cut = set(positions[len(positions) - 4 * n:])  # four frames per answer, in order
    if partial:
        before = [k for k in positions if k not in cut]
        cut |= {k for k in before[-4:] if session.frames[k][1] == status}
    return dataclasses.replace(session, frames=[f for k, f in enumerate(session.frames) if k not in cut])


@pytest.mark.parametrize("n, partial", [(1, False), (3, False), (0, True), (2, True),
                                        (OL.MAX_UNANSWERED_AT_END - 1, True), (OL.MAX_UNANSWERED_AT_END, False)])
def test_cycles_the_controller_did_not_answer_at_the_end_are_not_compared(n, partial):
    rep = R.replay_controller(_without_last_answers(R.load_session(GOLDEN), n, partial), parallel=False)
    left = CYCLES - n - partial
    assert rep.passed and rep.answers_recorded == rep.answers_replayed == left
    note = ("last answer was complete" if (n, partial) == (0, True)
            else f"the recording ends {n + partial} plant cycle(s) after the controller's last answer")
    assert any(note in x for x in rep.notes), rep.notes


def test_more_unanswered_cycles_at_the_end_stay_a_difference():
    n = OL.MAX_UNANSWERED_AT_END + 1
    rep = R.replay_controller(_without_last_answers(R.load_session(GOLDEN), n, False), parallel=False)
    assert not rep.passed and rep.answers_recorded == CYCLES - n and rep.answers_replayed == CYCLES
