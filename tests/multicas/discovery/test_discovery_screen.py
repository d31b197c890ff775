"""Discovery screening its candidates with counts before the GA2M trains the screen's choice."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from campus_files import campus_from_text
from test_algorithm import SMALL, door_records, operator_answer

from multicas.discovery import DiscoverySettings, discover
from multicas.discovery.ties import to_validate
from multicas.domain import build_domain
from multicas.feedback import CountsProfile, FeedbackLog
from multicas.ga2m import GA2MProfile
from multicas.profiles import screen_for
from operators.pool import load_pool


class CountingFactory:
    """GA2M profiles, counting how many were made."""

    def __init__(self) -> None:
        self.made = 0

    def __call__(self) -> GA2MProfile:
        self.made += 1
        return GA2MProfile(seed=11)


def test_the_screen_finds_the_feature_the_ga2m_finds_with_fewer_ga2m_fits(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, SMALL.read_text(encoding="utf-8"), "small.toml")
    operator = load_pool("paper", campus).operators[0]
    log = FeedbackLog(campus)
    log.extend(door_records(campus, operator_answer(operator), 1200, np.random.default_rng(3)))
    domain = build_domain(campus, {**campus.active, "door": ("region", "mechanism", "state")})
    found, made = [], []
    for screen in (None, CountsProfile):
        factory = CountingFactory()
        result = discover(log, domain, factory, np.random.default_rng(4), DiscoverySettings(k=3), screen=screen)
        assert result.accepted, result.reason
        found.append(result.features)
        made.append(factory.made)
    assert found == [("size",), ("size",)]
    assert made[1] < made[0]


def test_only_the_ga2m_is_screened() -> None:
    assert screen_for("ga2m") is CountsProfile
    assert screen_for("counts") is None


def test_a_pass_the_screen_sees_no_gain_in_is_rejected_without_a_ga2m_fit(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, SMALL.read_text(encoding="utf-8"), "small.toml")
    log = FeedbackLog(campus)
    log.extend(
        door_records(campus, lambda features, level, rng: bool(rng.random() < 0.5), 600, np.random.default_rng(5))
    )
    domain = build_domain(campus, campus.active)
    factory = CountingFactory()
    result = discover(log, domain, factory, np.random.default_rng(6), DiscoverySettings(k=3), screen=CountsProfile)
    assert not result.accepted
    assert "screened accuracy gain" in result.reason, result.reason
    assert result.evaluated
    assert factory.made == 1  # the action's own profile of step 1 only


def test_the_screen_also_validates_the_candidates_that_explain_the_action_best() -> None:
    # The sampled context ranks a proxy third and the cause fourth by noise (large campus, seed 4); across
    # the action's rows the cause explains more, so with k = 3 both are validated, in the score's order.
    ranked = [(("time_of_day",), 0.42), (("mechanism", "time_of_day"), 0.36), (("color", "mechanism"), 0.359),
              (("mechanism", "size"), 0.347), (("color",), 0.30), (("size",), 0.29)]  # fmt: skip
    loo = {ranked[0][0]: 0.55, ranked[1][0]: 0.60, ranked[2][0]: 0.78, ranked[3][0]: 0.93, ranked[4][0]: 0.70,
           ranked[5][0]: 0.74}  # fmt: skip

    def explains(group):
        return np.array([loo[d] for d in group])

    top = to_validate(ranked, explains, 3)
    assert [d for d, _ in top] == [d for d, _ in ranked[:4]] + [("size",)]
    assert to_validate(ranked, explains, 1) == [ranked[0], ranked[3]]
    assert to_validate(ranked[:2], explains, 3) == ranked[:2]
