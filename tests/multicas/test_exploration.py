"""Exploration against starvation: credible bounds on lambda, optimism where answers are scarce, gates."""

from __future__ import annotations

import numpy as np
import pytest

from multicas.campus import Campus
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.exploration import ExploreSettings, feedback_belief
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackRecord
from multicas.types import OPEN


def _log(campus: Campus, answers: list[bool]) -> FeedbackLog:
    """Level-1 answers at the tiny campus's b1 door (closed), in order."""
    log = FeedbackLog(campus)
    for i, yes in enumerate(answers):
        log.add(
            FeedbackRecord(
                record_id=f"r{i}",
                robot="robot_0",
                operator="op",
                episode=i,
                step=0,
                action="open",
                level=1,
                signal="approve" if yes else "disapprove",
                features={"region": "b1", "state": "closed", "size": "small", "mechanism": "push"},
            )
        )
    return log


def _belief(campus: Campus, answers: list[bool], settings: ExploreSettings):
    domain = build_domain(campus)
    log = _log(campus, answers)
    features = domain.active["door"]
    profiles = {"open": CountsProfile().fit(log.table("open"), features)} if answers else {}
    counts = {"open": CountsProfile().fit(log.table("open"), features)} if answers else {}
    belief = feedback_belief(domain, profiles, counts, settings)
    door = next(
        s for s in domain.obstacle_states if domain.obstacle_action[s] == OPEN and domain.features(s)["region"] == "b1"
    )
    return belief, int(door)


def test_bounds_contain_the_estimate_and_tighten_with_answers(tiny_campus: Campus) -> None:
    settings = ExploreSettings()
    widths = []
    for n in (0, 5, 40):
        belief, door = _belief(tiny_campus, [False] * n, settings)
        low, mean, high = (belief.lower[door, OPEN, 0], belief.mean[door, OPEN, 0], belief.upper[door, OPEN, 0])
        assert low <= mean <= high
        widths.append(high - low)
        assert belief.answers[door, OPEN] == n
    assert widths[0] > widths[1] > widths[2]


def test_optimism_only_while_answers_are_scarce(tiny_campus: Campus) -> None:
    settings = ExploreSettings(mode="optimistic", until=10)
    scarce, door = _belief(tiny_campus, [False] * 4, settings)
    plenty, _ = _belief(tiny_campus, [False] * 12, settings)
    assert scarce.for_planning(settings)[door, OPEN, 0] == scarce.upper[door, OPEN, 0] > scarce.mean[door, OPEN, 0]
    assert plenty.for_planning(settings)[door, OPEN, 0] == plenty.mean[door, OPEN, 0]
    off = ExploreSettings(mode="off")
    assert np.array_equal(scarce.for_planning(off), scarce.mean)
    assert np.array_equal(scarce.for_gates(off), scarce.mean)


def test_the_gates_read_the_cautious_side_of_the_bounds(tiny_campus: Campus) -> None:
    settings = ExploreSettings(mode="bounds")
    belief, door = _belief(tiny_campus, [False, False, False], settings)
    gates = belief.for_gates(settings)
    # Lowering to level 0 reads the upper bound of P(approve): three refusals are not enough to stop asking,
    assert belief.mean[door, OPEN, 0] < 0.25 < gates[door, OPEN, 0] == belief.upper[door, OPEN, 0]
    # raising to level 3 reads the lower bound of P(no override).
    assert gates[door, OPEN, 1] == belief.lower[door, OPEN, 1]
    assert np.array_equal(belief.for_planning(settings), belief.mean)  # no optimism in this mode


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"mode": "sometimes"}, "--explore"), ({"credibility": 1.0}, "credibility"), ({"until": -1}, "until")],
)
def test_bad_explore_settings_are_clear_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ExploreSettings(**kwargs)  # type: ignore[arg-type]
