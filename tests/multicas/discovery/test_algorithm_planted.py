"""Tests of one pass of Algorithm 1 (multicas.discovery.algorithm) on planted causal features and distractors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from campus_files import campus_from_text
from discovery_helpers import (
    BETA_OFF_B_CELLS,
    campus_toml,
    counts_factory,
    ga2m_factory,
    records_over_states,
    region_trap_campus,
    rule_operator,
    states_at,
)

from multicas.campus import load_campus
from multicas.discovery import (
    DiscoveryResult,
    DiscoverySettings,
    active_features,
    apply,
    discover,
)
from multicas.discovery.algorithm import Evaluated, _prefer_singles, validation_order
from multicas.discovery.scoring import inactive_features
from multicas.domain import DomainModel, build_domain
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackRecord
from operators.pool import load_pool

# -- empty and tiny data ---------------------------------------------------------------------------


def test_discovery_on_empty_or_tiny_data_does_nothing() -> None:
    campus = load_campus("reference")
    domain = build_domain(campus)
    log = FeedbackLog(campus)
    for factory in (counts_factory, ga2m_factory):
        result = discover(log, domain, factory, np.random.default_rng(0))
        assert not result.accepted
        assert "no indiscriminate state" in result.reason
        assert apply(domain.active, result) == {k: tuple(v) for k, v in domain.active.items()}
    operator = load_pool("paper", campus).operators[0]
    log.extend(records_over_states(campus, operator, 12, np.random.default_rng(1)))
    result = discover(log, domain, ga2m_factory, np.random.default_rng(0), DiscoverySettings(m=30))
    assert not result.accepted
    tiny = discover(log, domain, ga2m_factory, np.random.default_rng(0), DiscoverySettings(m=1))
    assert not tiny.accepted  # too few rows to gain anything, still no error
    assert isinstance(tiny, DiscoveryResult)


# -- planted causal features and distractors -------------------------------------------------------


def _alpha_decides_beta_correlates(tmp_path: Path) -> tuple[FeedbackLog, DomainModel]:
    """Ten doors in one region: the operator approves where alpha is on; beta agrees with alpha on 8 of them."""
    alpha = ["on"] * 5 + ["off"] * 5
    beta = ["on"] * 4 + ["off"] + ["on"] + ["off"] * 4
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={
                "region": ["b1"],
                "beta": ["on", "off"],
                "alpha": ["on", "off"],
                "state": ["closed", "open"],
            },
            doors=[{"region": "b1", "alpha": a, "beta": b} for a, b in zip(alpha, beta, strict=True)],
        ),
    )
    operator = rule_operator(tmp_path, campus, approve_door='[{ alpha = ["on"] }]')
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 800, np.random.default_rng(2)))
    domain = build_domain(campus)
    return log, domain


def test_causal_feature_beats_a_highly_correlated_distractor(tmp_path: Path) -> None:
    log, domain = _alpha_decides_beta_correlates(tmp_path)
    result = discover(log, domain, ga2m_factory, np.random.default_rng(3), DiscoverySettings(k=1))
    assert result.accepted, result.reason
    assert result.features == ("alpha",)
    assert result.feature_kinds == ("door",)
    scores = dict(result.candidates)
    assert scores[("alpha",)] > scores[("beta",)] > 0
    assert result.gain >= 0.1
    assert result.accuracy_new > 0.9
    assert apply(domain.active, result, log.campus)["door"] == ("region", "alpha", "state")


def test_no_new_indiscriminate_check_rejects_a_tied_distractor(tmp_path: Path) -> None:
    campus, operator, weights = region_trap_campus(tmp_path)
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 3000, np.random.default_rng(4), weights=weights))
    domain = build_domain(campus)
    settings = DiscoverySettings(k=1, pairs=False)
    result = discover(log, domain, counts_factory, np.random.default_rng(5), settings)
    assert result.state is not None
    assert result.state[1:3] in {(1, 1), (1, 3), (1, 5), (1, 7)}  # only region A is indiscriminate
    scores = dict(result.candidates)
    assert result.candidates[0][0] == ("beta",)
    assert scores[("beta",)] == pytest.approx(scores[("alpha",)])  # a perfect tie in A
    assert not result.accepted
    assert result.best == ("beta",)
    assert result.gain >= 0.1  # the validation gate alone would have let the distractor in
    assert result.p_value < 1e-10
    assert "indiscriminate" in result.reason
    assert sorted(domain.index[key] for key in result.broken) == states_at(domain, BETA_OFF_B_CELLS)
    assert apply(domain.active, result) == {k: tuple(v) for k, v in domain.active.items()}
    # With both candidates evaluated and validated in turn, the causal feature is accepted.
    both = discover(
        log, domain, counts_factory, np.random.default_rng(5), DiscoverySettings(k=2, pairs=False, try_all=True)
    )
    assert both.accepted, both.reason
    assert both.features == ("alpha",)
    # With pairs, alpha+gamma and beta+gamma (the human's rule, and its twin on these doors) tie on every
    # measure; whichever the draw picks gives way to its single feature, and beta is still never added.
    for seed in range(5, 10):
        result = discover(log, domain, counts_factory, np.random.default_rng(seed), DiscoverySettings(k=1))
        assert result.features in {(), ("alpha",)}, result.reason


# -- generic over campus feature spaces ------------------------------------------------------------


def test_discovers_a_door_feature_the_default_campuses_do_not_have(tmp_path: Path) -> None:
    sensors = ["ok", "faulty", "ok", "faulty", "ok", "faulty"]
    paint = ["red", "blue", "red", "blue", "blue", "red"]
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={
                "region": ["b1"],
                "paint": ["red", "blue"],
                "sensor": ["ok", "faulty"],
                "state": ["closed", "open"],
            },
            doors=[{"region": "b1", "sensor": s, "paint": p} for s, p in zip(sensors, paint, strict=True)],
        ),
    )
    operator = rule_operator(tmp_path, campus, approve_door='[{ sensor = ["ok"] }]')
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 1200, np.random.default_rng(8)))
    domain = build_domain(campus)
    result = discover(log, domain, ga2m_factory, np.random.default_rng(9))
    assert result.accepted, result.reason
    assert result.features == ("sensor",)
    assert result.kind == "door"
    assert result.action == "open"
    new_active = apply(domain.active, result, campus)
    assert new_active["door"] == ("region", "sensor", "state")
    # With the feature active no state is indiscriminate any more: the next pass does nothing.
    after = discover(log, build_domain(campus, new_active), ga2m_factory, np.random.default_rng(10))
    assert not after.accepted
    assert "no indiscriminate state" in after.reason


def test_discovers_a_global_feature(tmp_path: Path) -> None:
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={"region": ["b1"], "state": ["closed", "open"]},
            doors=[{"region": "b1"}, {"region": "b1"}],
            crosswalk_features={"region": ["r1"], "marking": ["new", "old"], "traffic": ["empty", "light", "busy"]},
            crosswalks=[{"region": "r1", "marking": m} for m in ("new", "old", "new")],
            global_features={"weather": ["clear", "fog"]},
        ),
    )
    operator = rule_operator(
        tmp_path, campus, approve_crosswalk='[{ weather = ["clear"], traffic = ["empty", "light"] }]'
    )
    log = FeedbackLog(campus)
    rng = np.random.default_rng(11)
    log.extend(records_over_states(campus, operator, 1500, rng, kind="crosswalk"))
    door_records = records_over_states(campus, operator, 300, rng, kind="door")
    log.extend(FeedbackRecord(**{**r.to_dict(), "record_id": r.record_id + "-door"}) for r in door_records)
    domain = build_domain(campus)
    result = discover(log, domain, ga2m_factory, np.random.default_rng(12))
    assert result.accepted, result.reason
    assert result.features == ("weather",)
    assert result.feature_kinds == ("crosswalk",)
    assert result.action == "cross"
    new_active = apply(domain.active, result, campus)
    # Found at crosswalks, the weather splits every state by its values, but only crosswalk contexts read
    # it: the door answers (which do not depend on it) keep their contexts, and a door pass may still add it.
    assert new_active["global"] == ()
    assert new_active["crosswalk"] == (*domain.active["crosswalk"], "weather")
    refined = build_domain(campus, new_active)
    assert refined.n_states == 2 * domain.n_states
    assert refined.globals == ("weather",)
    assert refined.feature_codes("crosswalk")[0] == (*domain.active["crosswalk"], "weather")
    assert refined.feature_codes("door")[0] == domain.feature_codes("door")[0]
    assert "weather" in inactive_features(refined, "door")


def test_reference_campus_paper_operator_journal_settings_find_the_causal_pair() -> None:
    campus = load_campus("reference")
    operator = load_pool("paper", campus).operators[0]
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 3000, np.random.default_rng(13)))
    domain = build_domain(campus)
    result = discover(log, domain, ga2m_factory, np.random.default_rng(14), DiscoverySettings(k=3))
    assert result.accepted, result.reason
    assert result.features == ("size", "mechanism")  # the paper human's causal features, no distractor
    # The current profiles may be given (as the run loop has them); the result is the same.
    current = {"open": ga2m_factory().fit(log.table("open"), active_features(domain, "door"))}
    again = discover(log, domain, ga2m_factory, np.random.default_rng(14), DiscoverySettings(k=3), profiles=current)
    assert again.features == result.features


def test_a_pair_gives_way_to_its_causal_feature_when_that_alone_is_as_good(tmp_path: Path) -> None:
    """Parsimony: "alpha+beta" is not added when "alpha" alone is within alpha of it."""
    log, domain = _alpha_decides_beta_correlates(tmp_path)
    settings = DiscoverySettings(k=3, parsimony=True)
    result = discover(log, domain, counts_factory, np.random.default_rng(3), settings)
    assert result.accepted, result.reason
    assert result.features == ("alpha",)
    evaluated = dict(result.evaluated)
    assert ("alpha",) in evaluated


def test_a_pair_the_human_really_needs_is_kept(tmp_path: Path) -> None:
    """Approval needs alpha AND gamma: neither alone comes within alpha of the pair, so the pair is added."""
    values = [("on", "on"), ("on", "off"), ("off", "on"), ("off", "off")] * 3
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={
                "region": ["b1"],
                "alpha": ["on", "off"],
                "gamma": ["on", "off"],
                "state": ["closed", "open"],
            },
            doors=[{"region": "b1", "alpha": a, "gamma": g} for a, g in values],
        ),
    )
    operator = rule_operator(tmp_path, campus, approve_door='[{ alpha = ["on"], gamma = ["on"] }]')
    log = FeedbackLog(campus)
    log.extend(records_over_states(campus, operator, 1200, np.random.default_rng(5)))
    result = discover(
        log, build_domain(campus), counts_factory, np.random.default_rng(6), DiscoverySettings(k=3, parsimony=True)
    )
    assert result.accepted, result.reason
    assert set(result.features) == {"alpha", "gamma"}


def _evaluated(candidate: tuple[str, ...], accuracy: float, values: int = 2, priority: float = 0.0) -> Evaluated:
    return Evaluated(
        candidate=candidate,
        score=0.5,
        accuracy=accuracy,
        accuracy_all=accuracy,
        explains=0.0,
        values=values,
        priority=priority,
        profile=CountsProfile(),
        right=np.zeros(0, dtype=bool),
    )


def test_prefer_singles_replaces_a_pair_only_within_alpha() -> None:
    def never(candidate: tuple[str, ...]) -> Evaluated:
        raise AssertionError(f"{candidate} was evaluated already")

    near = [_evaluated(("a", "b"), 0.95, 4), _evaluated(("a",), 0.90), _evaluated(("b",), 0.60)]
    kept = _prefer_singles(near, never, alpha=0.1)
    assert kept[validation_order(kept)[0]].candidate == ("a",)  # 0.90 is within 0.1 of 0.95: the pair gives way
    assert ("a", "b") not in [e.candidate for e in kept]
    far = [_evaluated(("a", "b"), 0.95, 4), _evaluated(("a",), 0.80), _evaluated(("b",), 0.60)]
    kept = _prefer_singles(far, never, alpha=0.1)
    assert kept[validation_order(kept)[0]].candidate == ("a", "b")  # the pair is clearly better: it stays
    # Singles that were not among the top k are evaluated on demand; equal ones are decided by the draw.
    fitted: list[tuple[str, ...]] = []
    drawn: dict[tuple[str, ...], float] = {("a",): -1.0, ("b",): 0.0}

    def evaluate(candidate: tuple[str, ...]) -> Evaluated:
        fitted.append(candidate)
        return _evaluated(candidate, 0.93, priority=drawn[candidate])

    kept = _prefer_singles([_evaluated(("a", "b"), 0.95, 4)], evaluate, alpha=0.1)
    assert sorted(fitted) == [("a",), ("b",)]
    assert [e.candidate for e in kept] == [("b",)]
