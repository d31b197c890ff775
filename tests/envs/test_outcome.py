"""The answer-to-outcome rule of campus_delivery_v0 (Eq. (1) at execution), every level x status x signal."""

from __future__ import annotations

import itertools

import pytest

from envs.campus_delivery.outcome import Outcome, outcome_table, resolve_outcome
from multicas.autonomy import CostModel
from multicas.errors import ConfigError
from multicas.types import AnswerStatus, Signal

OK, BUSY, TIMEOUT, ERROR = AnswerStatus.OK, AnswerStatus.BUSY, AnswerStatus.TIMEOUT, AnswerStatus.ERROR
#: Distinct costs per level, so that a mix-up of levels or of mu and rho shows.
COSTS = CostModel(human_cost=(10.0, 2.0, 1.0, 0.5), override_cost=7.0, autonomy_cost=(0.1, 0.2, 0.3, 0.4))
MU, RHO = COSTS.autonomy_cost, COSTS.human_cost
#: Every signal an authority could send: none, the four of Sigma, and one that does not exist.
SIGNALS = (None, "approve", "disapprove", "none", "override", "maybe")

# An "ok" answer, per (level, signal): happens, the signal that counts, the status that counts, rho.
OK_CASES = {
    # Level 0: the human performs the action; a signal means nothing there.
    (0, None): (True, None, OK, 10.0),
    (0, "approve"): (True, None, OK, 10.0),
    (0, "disapprove"): (True, None, OK, 10.0),
    (0, "none"): (True, None, OK, 10.0),
    (0, "override"): (True, None, OK, 10.0),
    (0, "maybe"): (True, None, OK, 10.0),
    # Level 1: approve / disapprove; anything else is an error and the robot stays.
    (1, None): (False, None, ERROR, 2.0),
    (1, "approve"): (True, "approve", OK, 2.0),
    (1, "disapprove"): (False, "disapprove", OK, 2.0),
    (1, "none"): (False, None, ERROR, 2.0),
    (1, "override"): (False, None, ERROR, 2.0),
    (1, "maybe"): (False, None, ERROR, 2.0),
    # Level 2: none / override (the action happens anyway, the human pays the override cost).
    (2, None): (False, None, ERROR, 1.0),
    (2, "approve"): (False, None, ERROR, 1.0),
    (2, "disapprove"): (False, None, ERROR, 1.0),
    (2, "none"): (True, "none", OK, 1.0),
    (2, "override"): (True, "override", OK, 1.0 + 7.0),
    (2, "maybe"): (False, None, ERROR, 1.0),
}


@pytest.mark.parametrize(("level", "signal"), list(OK_CASES))
def test_ok_answers(level: int, signal: str | None) -> None:
    happens, counted_signal, counted_status, human = OK_CASES[(level, signal)]
    expected = Outcome(happens, False, counted_signal, counted_status, MU[level], human)
    assert resolve_outcome(level, OK, signal, COSTS) == expected


@pytest.mark.parametrize(("level", "signal"), list(itertools.product(range(3), SIGNALS)))
def test_busy_means_the_robot_waits_at_the_domain_cost_only(level: int, signal: str | None) -> None:
    assert resolve_outcome(level, BUSY, signal, COSTS) == Outcome(False, True, None, BUSY, 0.0, 0.0)


@pytest.mark.parametrize(("level", "status", "signal"), list(itertools.product(range(3), (TIMEOUT, ERROR), SIGNALS)))
def test_timeout_and_error_mean_no_approval_at_full_cost(level: int, status: AnswerStatus, signal: str | None) -> None:
    assert resolve_outcome(level, status, signal, COSTS) == Outcome(False, False, None, status, MU[level], RHO[level])


def test_level_3_involves_nobody() -> None:
    assert resolve_outcome(3, None, None, COSTS) == Outcome(True, False, None, None, 0.4, 0.5)


def test_every_case_is_covered() -> None:
    covered = set(OK_CASES) | {(lv, s) for lv in range(3) for s in SIGNALS}
    assert covered == set(itertools.product(range(3), SIGNALS))
    assert set(AnswerStatus) == {OK, BUSY, TIMEOUT, ERROR}


def test_signal_members_and_their_strings_agree() -> None:
    for signal in Signal:
        for level, status in itertools.product(range(3), AnswerStatus):
            assert resolve_outcome(level, status, signal, COSTS) == resolve_outcome(level, status, signal.value, COSTS)


@pytest.mark.parametrize(
    ("level", "status", "signal", "message"),
    [
        (4, OK, None, "level must lie in 0..3"),
        (-1, OK, None, "level must lie in 0..3"),
        (3, OK, None, "nobody is asked"),
        (3, None, "approve", "nobody is asked"),
        (0, None, None, "needs the authority's answer"),
        (2, None, "none", "needs the authority's answer"),
    ],
)
def test_impossible_inputs_are_rejected(
    level: int, status: AnswerStatus | None, signal: str | None, message: str
) -> None:
    with pytest.raises(ConfigError, match=message):
        resolve_outcome(level, status, signal, COSTS)


def test_the_table_is_the_rule_for_every_known_input() -> None:
    table = outcome_table(COSTS)
    known = (None, *(s.value for s in Signal))
    expected_keys = {(lv, st, sg) for lv in range(3) for st in AnswerStatus for sg in known} | {(3, None, None)}
    assert set(table) == expected_keys
    for (level, status, signal), outcome in table.items():
        assert outcome == resolve_outcome(level, status, signal, COSTS)
    assert table[(2, OK, Signal.OVERRIDE)] is table[(2, OK, "override")]  # a member finds its string's entry
    assert table[(2, OK, "override")].human_cost == 8.0
    assert type(table[(1, OK, "approve")].signal) is str
