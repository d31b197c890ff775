"""Tests of multicas.feedback: records, the idempotent log, table codes, CountsProfile and feedback_array."""

from __future__ import annotations

import numpy as np
import pytest

from multicas.campus import Campus
from multicas.domain import build_domain
from multicas.errors import ConfigError, NotFittedError
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord, feedback_array, state_codes
from multicas.types import ACTION_INDEX, CROSS, OPEN

DOOR = {"region": "b1", "size": "small", "mechanism": "push", "state": "closed", "time_of_day": "morning"}


def record(n: int, level: int, signal: str, action: str = "open", **features: str) -> FeedbackRecord:
    return FeedbackRecord(
        record_id=f"r{n}",
        robot="robot_0",
        operator="op",
        episode=n // 10,
        step=n % 10,
        action=action,
        level=level,
        signal=signal,
        features={**DOOR, **features},
    )


def counts_log(campus: Campus) -> FeedbackLog:
    """b1: level 1 approve x3, disapprove x1; b2: level 2 override x2."""
    log = FeedbackLog(campus)
    signals = ["approve", "approve", "approve", "disapprove"]
    log.extend(record(i, 1, s, region="b1") for i, s in enumerate(signals))
    log.extend(record(10 + i, 2, "override", region="b2") for i in range(2))
    return log


def test_record_validation_and_helpers() -> None:
    with pytest.raises(ConfigError, match="level must be 1 or 2"):
        record(0, 0, "approve")
    with pytest.raises(ConfigError, match="unknown signal 'maybe'"):
        record(0, 1, "maybe")
    assert [record(0, 1, "approve").yes, record(0, 2, "none").yes] == [True, True]
    assert [record(0, 1, "disapprove").yes, record(0, 2, "override").yes] == [False, False]
    assert record(3, 1, "approve").to_dict()["features"] == DOOR
    assert FeedbackRecord.new_id("run", "robot_0", 1, 2) == FeedbackRecord.new_id("run", "robot_0", 1, 2)
    assert FeedbackRecord.new_id("run", "robot_0", 1, 2) != FeedbackRecord.new_id("run", "robot_1", 1, 2)


def test_log_is_idempotent_by_record_id(tiny_campus: Campus) -> None:
    log = FeedbackLog(tiny_campus)
    assert log.add(record(1, 1, "approve"))
    assert not log.add(record(1, 1, "approve"))
    assert not log.add(record(1, 2, "override"))  # same id, other content: still ignored
    assert len(log) == 1
    assert log.extend([record(1, 1, "approve"), record(2, 1, "disapprove"), record(2, 1, "disapprove")]) == 1
    assert [r.record_id for r in log.records()] == ["r1", "r2"]
    assert len(log.table("open")) == 2
    with pytest.raises(ConfigError, match="not an obstacle action"):
        log.add(record(3, 1, "approve", action="wait"))


def test_table_codes_follow_the_campus_value_order(tiny_campus: Campus) -> None:
    log = FeedbackLog(tiny_campus)
    log.add(record(1, 1, "approve"))
    log.add(record(2, 2, "override", region="b2", size="large", mechanism="pull", time_of_day="evening"))
    log.add(record(3, 1, "disapprove", size="huge"))  # a value the campus does not know
    table = log.table("open")
    assert table.columns == ("region", "size", "mechanism", "state", "time_of_day")
    assert table.cardinality == (2, 2, 2, 2, 2)
    np.testing.assert_array_equal(table.codes, [[0, 0, 0, 0, 0], [1, 1, 1, 0, 1], [0, -1, 0, 0, 0]])
    assert table.codes.dtype == np.int16
    np.testing.assert_array_equal(table.level, [1, 2, 1])
    np.testing.assert_array_equal(table.yes, [True, False, False])
    assert table.column_indices(["time_of_day", "region"]) == [4, 0]
    assert log.table("open") is table  # cached
    log.add(record(4, 2, "none"))
    assert len(log.table("open")) == 4  # rebuilt after a new record
    sub = log.table("open").subset(np.array([1, 3]))
    np.testing.assert_array_equal(sub.yes, [False, True])
    assert len(log.table("cross")) == 0
    assert log.table("cross").columns == ("region", "visibility", "traffic", "time_of_day")


def test_counts_profile_posterior_means_by_hand(tiny_campus: Campus) -> None:
    table = counts_log(tiny_campus).table("open")
    profile = CountsProfile().fit(table, ["region"])
    assert isinstance(profile, FeedbackProfile)
    assert profile.features == ("region",)
    codes = np.array([[0], [0], [1], [1]])
    got = profile.predict_yes(codes, np.array([1, 2, 1, 2]))
    # Each level backs off to the other level's answers: q = (n_yes(other) + 1) / (n(other) + 2).
    # b1 (level 1: 3 of 4 approved; no level 2): level 1: q = 1/2, (3 + 2 * 1/2) / (4 + 2) = 2/3;
    #     level 2: q = (3 + 1) / (4 + 2) = 2/3, (0 + 2 * 2/3) / (0 + 2) = 2/3.
    # b2 (level 2: 0 of 2; no level 1): level 1: q = 1/4, (0 + 2 * 1/4) / 2 = 1/4; level 2: (0 + 1) / 4 = 1/4.
    np.testing.assert_allclose(got, [2 / 3, 2 / 3, 1 / 4, 1 / 4])
    np.testing.assert_array_equal(profile.context_counts(codes), [4, 4, 2, 2])
    stats = profile.context_stats(codes)  # (any, l1, l2) x (n, n_yes) per row
    np.testing.assert_array_equal(stats[0], [[4, 3], [4, 3], [0, 0]])
    np.testing.assert_array_equal(stats[2], [[2, 0], [0, 0], [2, 0]])
    # prior_strength 4: b1 level 1: (3 + 4 * 1/2) / (4 + 4) = 5/8.
    strong = CountsProfile(prior_strength=4.0).fit(table, ["region"])
    assert strong.predict_yes(np.array([[0]]), np.array([1]))[0] == pytest.approx(5 / 8)


def test_counts_profile_uniform_prior_without_data(tiny_campus: Campus) -> None:
    table = counts_log(tiny_campus).table("open")
    profile = CountsProfile().fit(table, ["size"])  # every row says small
    np.testing.assert_allclose(profile.predict_yes(np.array([[1], [1]]), np.array([1, 2])), 0.5)
    empty = CountsProfile().fit(FeedbackLog(tiny_campus).table("open"), ["region", "size"])
    np.testing.assert_allclose(empty.predict_yes(np.array([[0, 0], [1, 1]]), np.array([1, 2])), 0.5)
    np.testing.assert_array_equal(empty.context_counts(np.array([[0, 0]])), [0])
    with pytest.raises(NotFittedError):
        CountsProfile().predict_yes(np.array([[0]]), np.array([1]))
    with pytest.raises(NotFittedError):
        CountsProfile().context_counts(np.array([[0]]))


def test_feedback_array_defaults(tiny_campus: Campus) -> None:
    domain = build_domain(tiny_campus)
    out = feedback_array(domain, {})
    assert out.shape == (domain.n_states, 7, 2)
    np.testing.assert_array_equal(out[domain.flagged], 0.5)  # no profile yet: the uniform prior
    np.testing.assert_array_equal(out[~domain.flagged], 1.0)  # nobody weighs in off the obstacles


def test_feedback_array_uses_the_fitted_profile_per_level(tiny_campus: Campus) -> None:
    domain = build_domain(tiny_campus)
    profile = CountsProfile().fit(counts_log(tiny_campus).table("open"), ["region"])
    out = feedback_array(domain, {"open": profile})
    doors = np.flatnonzero(domain.obstacle_action == OPEN)
    regions = [domain.features(int(s))["region"] for s in doors]
    expected = {"b1": (2 / 3, 2 / 3), "b2": (1 / 4, 1 / 4)}
    np.testing.assert_allclose(out[doors, OPEN], [expected[r] for r in regions])
    crosswalks = np.flatnonzero(domain.obstacle_action == CROSS)
    np.testing.assert_array_equal(out[crosswalks, CROSS], 0.5)
    np.testing.assert_array_equal(out[~domain.flagged], 1.0)


def test_state_codes_are_the_values_each_state_senses(tiny_campus: Campus) -> None:
    domain = build_domain(tiny_campus, {**tiny_campus.active, "door": ("region", "size", "state")})
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX["open"])
    features = ("size", "region")
    codes = state_codes(domain, features, states, "door")
    for row, s in zip(codes, states, strict=True):
        values = domain.features(int(s))
        assert [tiny_campus.feature_values("door", f)[c] for f, c in zip(features, row, strict=True)] == [
            values[f] for f in features
        ]
    assert state_codes(domain, features, states, "door") is not codes  # a copy: callers may change it
    with pytest.raises(ConfigError, match="mechanism"):
        state_codes(domain, ("mechanism",), states, "door")
