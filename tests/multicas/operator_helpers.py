"""Synthetic feedback of several operators at the doors of a campus (for the operator-model tests)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from multicas.campus import Campus
from multicas.domain import build_domain, complete_features
from multicas.feedback import FeedbackLog, FeedbackRecord
from multicas.types import ACTION_INDEX, signal_for

Rule = Callable[[Mapping[str, str]], bool]


def door_log(
    campus: Campus,
    operators: Mapping[str, Rule],
    n: int,
    seed: int = 0,
    noise: float = 0.05,
    shares: Sequence[float] | None = None,
) -> FeedbackLog:
    """``n`` door answers at random door states of the complete model; the operator of each is drawn with
    ``shares`` (uniform by default); with probability ``noise`` an answer is a coin flip."""
    rng = np.random.default_rng(seed)
    domain = build_domain(campus, complete_features(campus))
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX["open"])
    names = list(operators)
    p = None if shares is None else np.asarray(shares, dtype=float) / np.sum(shares)
    log = FeedbackLog(campus)
    for step in range(n):
        s = int(rng.choice(states))
        who = names[int(rng.choice(len(names), p=p))]
        features = domain.features(s)
        level = int(rng.integers(1, 3))
        yes = bool(rng.random() < 0.5) if rng.random() < noise else operators[who](features)
        log.add(
            FeedbackRecord(
                record_id=f"r{step}",
                robot="robot_0",
                operator=who,
                episode=step // 50,
                step=step,
                action="open",
                level=level,
                signal=signal_for(level, yes).value,
                features=features,
            )
        )
    return log
