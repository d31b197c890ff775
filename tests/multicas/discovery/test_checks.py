"""Tests of multicas.discovery.checks: the seeded split, indiscriminate states, the significance test and the
posterior-guarded "no new indiscriminate states" check."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from campus_files import campus_from_text
from discovery_helpers import (
    BETA_OFF_B_CELLS,
    _toml_list,
    campus_toml,
    records_over_states,
    region_trap_campus,
    rule_operator,
    states_at,
    table_of,
)

from multicas.campus import Campus
from multicas.discovery import (
    DiscoverySettings,
    active_features,
    context_counts,
    indiscriminate_states,
    newly_indiscriminate,
    split,
)
from multicas.discovery.checks import credibly_ambiguous, level_counts, sign_test
from multicas.domain import build_domain
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackRecord
from multicas.types import ACTION_INDEX, N_ACTIONS, signal_for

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

    assert not ambiguous(0, 0)  # no answers leave the prior odds: 1/2 < 0.9
    assert not ambiguous(1, 0)
    assert not ambiguous(0, 1)
    assert not ambiguous(9, 1)
    assert not ambiguous(40, 1)
    # One stray answer among a few is what a 5%-noise operator gives often: not credible ambiguity.
    assert not ambiguous(1, 1)
    assert not ambiguous(1, 3)
    assert not ambiguous(2, 8)
    assert ambiguous(2, 2)
    assert ambiguous(3, 7)
    assert ambiguous(30, 30)
    # Stronger prior odds for ambiguity make fewer answers enough.
    assert bool(credibly_ambiguous(np.array([[[2, 1], [0, 0]]], dtype=float), 0.1, odds=4.0)[0])
    # Level 2 is judged on its own answers.
    level2 = np.array([[[5, 5], [4, 2]]], dtype=float)
    assert credibly_ambiguous(level2, 0.1)[0]


def test_level_counts_split_the_context_rows_by_level(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, CAMPUS)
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
    campus = campus_from_text(tmp_path, CAMPUS)
    # r2 has 27 < m rows: 25 yes. Its wet rows split 2 / 2: refined by weather, that context is credibly 50/50.
    r2 = [("r2", "dry", 1, True)] * 23 + [("r2", "wet", 1, True)] * 2 + [("r2", "wet", 1, False)] * 2
    assert len(r2) < 30
    broken = guard_check(campus, R1 + r2)
    np.testing.assert_array_equal(broken, r2_closed_states(campus))


def test_an_unseen_or_barely_seen_refined_context_does_not_block(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, CAMPUS)
    # r2: consistent yes when dry or wet; snow (a refined context of every r2 state) is never seen ...
    r2 = [("r2", "dry", 1, True)] * 20 + [("r2", "wet", 1, True)] * 5
    assert guard_check(campus, R1 + r2).size == 0
    # ... or seen once, with a no.
    assert guard_check(campus, [*R1, *r2, ("r2", "snow", 1, False)]).size == 0
    # A state with no rows at all is not broken either (every refined context is unseen).
    assert guard_check(campus, R1).size == 0


def test_an_already_ambiguous_small_context_is_not_newly_broken(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, CAMPUS)
    # r2's own rows (3 yes, 3 no) credibly show ambiguity before any refinement: nothing new breaks there.
    r2 = [("r2", "dry", 1, True)] * 3 + [("r2", "wet", 1, False)] * 3
    assert guard_check(campus, R1 + r2).size == 0


def test_split_is_seeded_disjoint_and_complete() -> None:
    train, val = split(100, np.random.default_rng(3), 0.75)
    assert len(train) == 75
    assert len(val) == 25
    assert not set(train) & set(val)
    assert sorted({*train, *val}) == list(range(100))
    again, _ = split(100, np.random.default_rng(3), 0.75)
    np.testing.assert_array_equal(train, again)
    assert [len(p) for p in split(2, np.random.default_rng(0))] == [1, 1]
    assert [len(p) for p in split(0, np.random.default_rng(0))] == [0, 0]


def test_context_counts_and_indiscriminate_states_thresholds(tmp_path: Path) -> None:
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={"region": ["b1", "b2"], "size": ["s", "l"], "state": ["closed", "open"]},
            doors=[{"region": "b1", "size": "s"}, {"region": "b2", "size": "l"}],
        ),
    )
    domain = build_domain(campus)
    cols = campus.kind_features("door")
    # region b1 (code 0) closed: 40 rows, region b2 (code 1) closed: 20 rows.
    rows = [(0, 0, 0)] * 40 + [(1, 1, 0)] * 20
    table = table_of(cols, (2, 2, 2), rows, [1] * 60, [True] * 60)
    np.testing.assert_array_equal(
        context_counts(table, ("region", "state"), np.array([[0, 0], [1, 0], [0, 1]])), [40, 20, 0]
    )
    a = ACTION_INDEX["open"]
    feedback = np.ones((domain.n_states, N_ACTIONS, 2))
    doors = np.flatnonzero(domain.obstacle_action == a)
    feedback[doors, a, 0] = 0.9  # exactly 1 - delta at level 1: indiscriminate
    feedback[doors, a, 1] = 0.95
    found = indiscriminate_states(domain, feedback, {"open": table}, DiscoverySettings(m=30))
    b1 = {int(s) for s in doors if domain.features(int(s))["region"] == "b1"}
    assert {s for s, _ in found} == b1  # b2 has only 20 < m rows
    assert all(action == "open" for _, action in found)
    feedback[doors, a, 0] = 0.91
    assert indiscriminate_states(domain, feedback, {"open": table}, DiscoverySettings(m=30)) == []
    assert len(indiscriminate_states(domain, feedback, {"open": table}, DiscoverySettings(m=10, delta=0.08))) == 8


def test_newly_indiscriminate_flags_exactly_the_broken_states(tmp_path: Path) -> None:
    campus, operator, weights = region_trap_campus(tmp_path)
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 3000, np.random.default_rng(6), weights=weights))
    domain = build_domain(campus)
    table = log.table("open")
    settings = DiscoverySettings()
    active = active_features(domain, "door")
    current = CountsProfile().fit(table, active)
    with_beta = CountsProfile().fit(table, ("region", "beta", "state"))
    with_alpha = CountsProfile().fit(table, ("region", "alpha", "state"))
    broken = newly_indiscriminate(domain, table, current, with_beta, settings)
    np.testing.assert_array_equal(broken, states_at(domain, BETA_OFF_B_CELLS))
    assert newly_indiscriminate(domain, table, current, with_alpha, settings).size == 0
    # With m above every context's count the definition alone cannot flag anything, but the posterior guard
    # still does: the beta-off contexts of B0 and B1 are credibly 50/50 on their rows.
    few = newly_indiscriminate(domain, table, current, with_beta, DiscoverySettings(m=10_000))
    np.testing.assert_array_equal(few, states_at(domain, BETA_OFF_B_CELLS))
    assert newly_indiscriminate(domain, table, current, with_alpha, DiscoverySettings(m=10_000)).size == 0


def test_newly_indiscriminate_refines_by_every_value_of_a_global_feature(tmp_path: Path) -> None:
    weather = ["clear", "sunny", "mild", "cloudy", "windy", "dry", "grey", "warm", "cool", "storm"]
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={"region": ["b1"], "paint": ["red", "blue"], "state": ["closed", "open"]},
            doors=[{"region": "b1", "paint": p} for p in ("red", "blue", "red", "blue")],
            global_features={"weather": weather},
        ),
    )
    # Approve unless it storms at a blue door: 95% yes overall, 50% yes in storms.
    operator = rule_operator(
        tmp_path,
        campus,
        approve_door=f'[{{ weather = {_toml_list(weather[:-1])} }}, {{ paint = ["red"] }}]',
        noise=0.0,
    )
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 3000, np.random.default_rng(7)))
    domain = build_domain(campus)
    table = log.table("open")
    current = CountsProfile().fit(table, active_features(domain, "door"))
    with_weather = CountsProfile().fit(table, ("region", "state", "weather"))
    broken = newly_indiscriminate(domain, table, current, with_weather, DiscoverySettings())
    np.testing.assert_array_equal(broken, np.flatnonzero(domain.obstacle_action >= 0))
