"""Discovery screening its candidates with counts before the GA2M trains the screen's choice."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from campus_files import campus_from_text
from test_algorithm import SMALL, door_records, operator_answer

from multicas.discovery import DiscoverySettings, discover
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
