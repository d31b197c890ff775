"""Tests of multicas.discovery.engine: Algorithm 1 after every episode over a growing log, on the small campus."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pytest

import multicas.discovery.engine as engine_module
from multicas.campus import Campus, load_campus
from multicas.discovery import DiscoveryEngine, FeatureUpdate
from multicas.discovery.engine import REVISIT_GROWTH, RUN_SETTINGS
from multicas.domain import build_domain, complete_features, normalise_features
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackRecord
from multicas.types import ACTION_INDEX, signal_for
from operators.pool import load_pool

Answer = Callable[[Mapping[str, str], int, np.random.Generator], bool]


@pytest.fixture(scope="module")
def campus() -> Campus:
    return load_campus("small")


def door_records(
    campus: Campus,
    answer: Answer,
    n: int,
    seed: int,
    *,
    start: int = 0,
    operator: str = "op_a",
    action: str = "open",
) -> list[FeedbackRecord]:
    """``n`` answers at random states of ``action`` of the complete model (levels 1 and 2), ids from ``start``."""
    rng = np.random.default_rng(seed)
    domain = build_domain(campus, complete_features(campus))
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX[action])
    out = []
    for step in range(start, start + n):
        features = domain.features(int(rng.choice(states)))
        level = int(rng.integers(1, 3))
        out.append(
            FeedbackRecord(
                record_id=f"rec-{step}",
                robot="robot_0",
                operator=operator,
                episode=step // 100,
                step=step % 100,
                action=action,
                level=level,
                signal=signal_for(level, answer(features, level, rng)).value,
                features=features,
            )
        )
    return out


def paper(campus: Campus) -> Answer:
    """The paper's operator: approves doors by mechanism and size, which the small campus starts without."""
    operator = load_pool("paper", campus).operators[0]
    return lambda features, level, rng: operator.answer("open", level, features, rng).is_yes


def coin(features: Mapping[str, str], level: int, rng: np.random.Generator) -> bool:
    return bool(rng.random() < 0.5)


def engine(campus: Campus, seed: int = 0, **kwargs: Any) -> DiscoveryEngine:
    return DiscoveryEngine(campus, CountsProfile, np.random.default_rng(seed), **kwargs)


def spy(monkeypatch: pytest.MonkeyPatch, name: str) -> list[dict[str, Any]]:
    """Record the keyword arguments of every call of ``multicas.discovery.engine.<name>``."""
    calls: list[dict[str, Any]] = []
    real = getattr(engine_module, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(engine_module, name, wrapper)
    return calls


def test_a_new_engine_starts_from_the_campus_and_refuses_unknown_operator_models(campus: Campus) -> None:
    fresh = engine(campus)
    assert fresh.version == 0
    assert fresh.accepted == []
    assert fresh.active == normalise_features(campus, campus.active)
    assert fresh.active["door"] == ("region", "state")
    assert fresh.scope == "shared"
    assert fresh.settings == RUN_SETTINGS
    assert RUN_SETTINGS.k == 3
    assert len(fresh.log) == 0
    with pytest.raises(ConfigError, match="unknown operator model 'democracy'"):
        engine(campus, operator_model="democracy")


def test_an_accepted_feature_gives_a_versioned_update_and_changes_the_engine(campus: Campus) -> None:
    discovery = engine(campus)
    records = door_records(campus, paper(campus), 1500, seed=0)
    update = discovery.on_step(4, records)
    assert isinstance(update, FeatureUpdate)
    assert update.version == 1
    assert update.scope == "shared"
    assert update.episode == 4
    assert set(update.added) == {"size", "mechanism"}  # what the paper's operator decides by
    assert set(update.active["door"]) == {"region", "state", "size", "mechanism"}
    assert update.active["crosswalk"] == campus.active["crosswalk"]
    assert discovery.active == update.active
    assert discovery.version == 1
    assert set(discovery.domain.active["door"]) == set(update.active["door"])  # plans use the new model
    ((episode, result),) = discovery.accepted
    assert episode == 4
    assert result.accepted
    assert tuple(result.features) == update.added
    assert result.explains == ("all=op_a",)
    assert FeatureUpdate.from_json(update.to_json()) == update


def test_records_are_taken_in_idempotently(campus: Campus) -> None:
    discovery = engine(campus)
    records = door_records(campus, paper(campus), 1500, seed=1)
    assert discovery.on_step(0, records) is not None
    assert discovery.on_step(1, records) is None  # the same records again: nothing new to learn from
    assert discovery.on_step(2, records[:500]) is None
    assert len(discovery.log) == 1500
    assert discovery.version == 1


def test_the_update_names_the_engines_scope(campus: Campus) -> None:
    mine = engine(campus, scope="robot_3")
    update = mine.on_step(0, door_records(campus, paper(campus), 1500, seed=2))
    assert update is not None
    assert update.scope == "robot_3"


def test_the_arrival_order_of_records_does_not_change_the_outcome(campus: Campus) -> None:
    """In memory and over Zenoh the same records arrive in different orders; the seeded split must not see it."""
    records = door_records(campus, paper(campus), 900, seed=3)
    shuffled = [records[i] for i in np.random.default_rng(9).permutation(len(records))]
    outcomes = []
    for batch in (records, shuffled, list(reversed(records))):
        discovery = engine(campus, seed=5)
        outcomes.append((discovery.on_step(0, batch), [r.features for _, r in discovery.accepted]))
    assert outcomes[0] == outcomes[1] == outcomes[2]


def test_a_rejected_action_is_revisited_only_after_it_grew_by_the_revisit_share(
    campus: Campus, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = spy(monkeypatch, "discover")
    discovery = engine(campus, seed=1)
    assert discovery.on_step(0, door_records(campus, coin, 600, seed=0)) is None  # coin flips: nothing explains them
    assert "open" in calls[-1]["sample_actions"]
    more = 600 * REVISIT_GROWTH
    assert discovery.on_step(1, door_records(campus, coin, int(more) - 10, seed=1, start=600)) is None
    assert "open" not in calls[-1]["sample_actions"]  # nearly the same evidence: the test is not repeated
    assert discovery.on_step(2, door_records(campus, coin, 20, seed=2, start=2000)) is None
    assert "open" in calls[-1]["sample_actions"]  # 10% more answers: worth a new look
    assert all(c["profiles"] is discovery.profiles for c in calls)  # the engine's refitted profiles are reused
    assert set(discovery.profiles) == {"open"}  # only actions with at least m answers get a profile


def test_pooled_discovery_counts_every_operator_alike(campus: Campus, monkeypatch: pytest.MonkeyPatch) -> None:
    grouped = spy(monkeypatch, "grouped_discover")
    pooled = spy(monkeypatch, "discover")
    discovery = engine(campus)
    records = door_records(campus, paper(campus), 800, seed=4, operator="op_a")
    records += door_records(campus, paper(campus), 800, seed=5, start=800, operator="op_b")
    update = discovery.on_step(0, records)
    assert update is not None
    assert (len(pooled), len(grouped)) == (1, 0)
    assert discovery.accepted[-1][1].explains == ("all=op_a+op_b",)


@pytest.mark.parametrize("model", ["per-operator", "mixture"])
def test_grouped_models_work_within_groups_once_two_operators_answered(
    campus: Campus, monkeypatch: pytest.MonkeyPatch, model: str
) -> None:
    grouped = spy(monkeypatch, "grouped_discover")
    pooled = spy(monkeypatch, "discover")
    discovery = engine(campus, operator_model=model)
    assert discovery.operator_model == model
    discovery.on_step(0, door_records(campus, coin, 100, seed=6, operator="op_a"))
    assert (len(pooled), len(grouped)) == (1, 0)  # a single operator so far: pooled is the same thing
    records = door_records(campus, paper(campus), 1500, seed=7, start=100, operator="op_b")
    update = discovery.on_step(1, records)
    assert (len(pooled), len(grouped)) == (1, 1)
    assert update is not None
    assert set(update.added) == {"size", "mechanism"}
    # The feature explains op_b's answers (its group), not op_a's coin flips: not "all=op_a+op_b".
    assert discovery.accepted[-1][1].explains == (("op_b",) if model == "per-operator" else ("t1=op_b",))


def test_a_second_feature_gets_the_next_version_and_keeps_the_first(campus: Campus) -> None:
    discovery = engine(campus)
    assert discovery.on_step(0, door_records(campus, paper(campus), 1500, seed=8)) is not None
    door = discovery.active["door"]

    def by_visibility(features: Mapping[str, str], level: int, rng: np.random.Generator) -> bool:
        return features["visibility"] == "high"

    crossings = door_records(campus, by_visibility, 1500, seed=9, start=1500, action="cross")
    update = discovery.on_step(7, crossings)
    assert update is not None
    assert (update.version, update.episode, update.added) == (2, 7, ("visibility",))
    assert update.active["door"] == door
    assert "visibility" in update.active["crosswalk"]
    assert [episode for episode, _ in discovery.accepted] == [0, 7]
