"""The discovery engine over a growing log: a rejected action is revisited only once its data grew."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_algorithm import door_records

from multicas.campus import load_campus
from multicas.discovery import DiscoveryEngine
from multicas.discovery.engine import REVISIT_GROWTH
from multicas.feedback import CountsProfile, FeedbackProfile


class CountingFactory:
    """Fresh counts profiles, counting how many a pass asked for (each is a candidate fit)."""

    def __init__(self) -> None:
        self.made = 0

    def __call__(self) -> FeedbackProfile:
        self.made += 1
        return CountsProfile()


@pytest.mark.parametrize("model", ["pooled", "mixture"])
def test_a_rejected_action_is_not_tested_again_until_it_has_more_answers(model: str) -> None:
    campus = load_campus("small")
    rng = np.random.default_rng(4)
    # Two operators who answer at random: every context is indiscriminate and no feature explains it.
    records = [
        replace(r, operator=f"op_{i % 2}", record_id=f"r{i}")
        for i, r in enumerate(door_records(campus, lambda f, lvl, g: bool(g.random() < 0.5), 900, rng))
    ]
    factory = CountingFactory()
    engine = DiscoveryEngine(campus, factory, np.random.default_rng(0), operator_model=model)
    first = 600
    assert engine.on_step(0, records[:first]) is None
    tested = factory.made
    assert tested > 0  # the pass trained candidates, and rejected them
    grown = int(first * (1 + REVISIT_GROWTH))
    assert engine.on_step(1, records[first : grown - 5]) is None
    assert factory.made == tested  # not enough new answers: no candidate is trained again
    assert engine.on_step(2, records[grown - 5 : grown + 5]) is None
    assert factory.made > tested  # grown by the revisit share: tested again
