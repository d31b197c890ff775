"""Tests of the significance test and of the posterior-guarded "no new indiscriminate states" check."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from multicas.campus import Campus, load_campus
from multicas.discovery import DiscoverySettings, active_features, newly_indiscriminate
from multicas.discovery.checks import credibly_ambiguous, level_counts, sign_test
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackRecord
from multicas.types import ACTION_INDEX, signal_for

CAMPUS = """
name = "guard"
grid = '''
a . . . b
X D X D X
c . . . d
'''
[features.door]
region = ["r1", "r2"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
traffic = ["empty", "light", "busy"]
[features.global]
weather = ["dry", "wet", "snow"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
[[obstacle]]
at = [1, 1]
region = "r1"
[[obstacle]]
at = [1, 3]
region = "r2"
"""


def guard_campus(tmp_path: Path) -> Campus:
    path = tmp_path / "campus.toml"
    path.write_text(CAMPUS, encoding="utf-8")
    return load_campus(path)


def records(rows: Sequence[tuple[str, str, int, bool]]) -> list[FeedbackRecord]:
    """Closed-door records from (region, weather, level, yes) rows."""
    return [
        FeedbackRecord(
            record_id=f"r{i}",
            robot="r0",
            operator="o",
            episode=0,
            step=i,
            action="open",
            level=level,
            signal=signal_for(level, yes).value,
            features={"region": region, "state": "closed", "weather": weather},
        )
        for i, (region, weather, level, yes) in enumerate(rows)
    ]


def test_sign_test_by_hand() -> None:
    def run(b: int, c: int, same: int = 3) -> tuple[int, int, float]:
        new = np.array([True] * b + [False] * c + [True] * same)
        current = np.array([False] * b + [True] * c + [True] * same)
        return sign_test(new, current)

    assert run(1, 0) == (1, 0, 0.5)  # one row of gain: a coin flip
    assert run(4, 0) == (4, 0, 0.0625)
    b, c, p = run(5, 1)
    assert (b, c) == (5, 1)
    assert p == pytest.approx(7 / 64)  # P(Bin(6, 1/2) >= 5)
    assert run(0, 2)[2] == 1.0
    assert run(0, 0)[2] == 1.0
    for c in range(10):  # a net gain of one row has p = 1/2 exactly
        assert run(c + 1, c)[2] == 0.5


def test_credible_ambiguity_needs_disagreeing_answers() -> None:
    def ambiguous(yes: int, no: int) -> bool:
        counts = np.array([[[yes + no, yes], [0, 0]]], dtype=float)
        return bool(credibly_ambiguous(counts, 0.1)[0])

    assert not ambiguous(0, 0)  # the uniform prior puts 0.8 < 0.9 on [0.1, 0.9]
    assert not ambiguous(1, 0)
    assert not ambiguous(0, 1)
    assert not ambiguous(9, 1)
    assert not ambiguous(40, 1)
    assert ambiguous(1, 1)
    assert ambiguous(2, 2)
    assert ambiguous(30, 30)
    # Level 2 is judged on its own answers.
    level2 = np.array([[[5, 5], [4, 2]]], dtype=float)
    assert credibly_ambiguous(level2, 0.1)[0]


def test_level_counts_split_the_context_rows_by_level(tmp_path: Path) -> None:
    campus = guard_campus(tmp_path)
    log = FeedbackLog(campus)
    log.extend(
        records([("r1", "dry", 1, True), ("r1", "wet", 2, False), ("r1", "dry", 2, True), ("r2", "dry", 1, False)])
    )
    counts = level_counts(log.table("open"), ("region", "state"), np.array([[0, 0], [1, 0], [0, 1]]))
    np.testing.assert_array_equal(counts[0], [[1, 1], [2, 1]])
    np.testing.assert_array_equal(counts[1], [[1, 0], [0, 0]])
    np.testing.assert_array_equal(counts[2], [[0, 0], [0, 0]])


def r2_closed_states(campus: Campus) -> list[int]:
    domain = build_domain(campus)
    doors = np.flatnonzero(domain.obstacle_action == ACTION_INDEX["open"])
    return [int(s) for s in doors if domain.features(int(s)) == {"region": "r2", "state": "closed"}]


def guard_check(campus: Campus, rows: Sequence[tuple[str, str, int, bool]]) -> np.ndarray:
    """The states refining by weather would break, with counts profiles on every row."""
    log = FeedbackLog(campus)
    log.extend(records(rows))
    table = log.table("open")
    domain = build_domain(campus)
    current = CountsProfile().fit(table, active_features(domain, "door"))
    with_weather = CountsProfile().fit(table, ("region", "state", "weather"))
    return newly_indiscriminate(domain, table, current, with_weather, DiscoverySettings(m=30))


#: The sampled region: 100 closed-door rows, half of them yes.
R1 = [("r1", "dry", 1 + i % 2, i % 4 < 2) for i in range(100)]


def test_the_posterior_guard_rejects_a_refinement_that_credibly_breaks_a_small_context(tmp_path: Path) -> None:
    campus = guard_campus(tmp_path)
    # r2 has 27 < m rows: 25 yes. Its wet rows split 2 / 2: refined by weather, that context is credibly 50/50.
    r2 = [("r2", "dry", 1, True)] * 23 + [("r2", "wet", 1, True)] * 2 + [("r2", "wet", 1, False)] * 2
    assert len(r2) < 30
    broken = guard_check(campus, R1 + r2)
    np.testing.assert_array_equal(broken, r2_closed_states(campus))


def test_an_unseen_or_barely_seen_refined_context_does_not_block(tmp_path: Path) -> None:
    campus = guard_campus(tmp_path)
    # r2: consistent yes when dry or wet; snow (a refined context of every r2 state) is never seen ...
    r2 = [("r2", "dry", 1, True)] * 20 + [("r2", "wet", 1, True)] * 5
    assert guard_check(campus, R1 + r2).size == 0
    # ... or seen once, with a no.
    assert guard_check(campus, [*R1, *r2, ("r2", "snow", 1, False)]).size == 0
    # A state with no rows at all is not broken either (every refined context is unseen).
    assert guard_check(campus, R1).size == 0


def test_an_already_ambiguous_small_context_is_not_newly_broken(tmp_path: Path) -> None:
    campus = guard_campus(tmp_path)
    # r2's own rows (3 yes, 3 no) credibly show ambiguity before any refinement: nothing new breaks there.
    r2 = [("r2", "dry", 1, True)] * 3 + [("r2", "wet", 1, False)] * 3
    assert guard_check(campus, R1 + r2).size == 0


@pytest.mark.parametrize(
    "kwargs",
    [{"significance": 0.5}, {"significance": 0.0}, {"min_validation_rows": 0}, {"ambiguity_prior": 0.0}],
)
def test_new_settings_are_validated(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        DiscoverySettings(**kwargs)


def test_the_test_level_and_the_context_minimum_follow_delta() -> None:
    assert DiscoverySettings().level == 0.1
    assert DiscoverySettings().context_rows == 4  # 2^-4 = 0.0625 <= 0.1 < 2^-3
    assert DiscoverySettings(significance=0.05).context_rows == 5
    assert DiscoverySettings(delta=0.2).context_rows == 3
    assert DiscoverySettings(min_validation_rows=12).context_rows == 12
