"""Tests of feature discovery, Algorithm 1 (multicas.discovery)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest

from multicas.campus import Campus, load_campus
from multicas.discovery import (
    DiscoveryResult,
    DiscoverySettings,
    active_features,
    apply,
    candidate_sets,
    context_counts,
    discover,
    discrimination_scores,
    indiscriminate_states,
    newly_indiscriminate,
    rank_candidates,
    split,
)
from multicas.discovery.algorithm import Evaluated, _prefer_singles, validation_order
from multicas.domain import DomainModel, build_domain, complete_features
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackRecord, FeedbackTable
from multicas.ga2m import GA2MProfile
from multicas.types import ACTION_INDEX, N_ACTIONS, OBSTACLE_ACTION
from operators.pool import SimulatedOperator, load_pool

# -- helpers ---------------------------------------------------------------------------------------


def _toml_list(values: Sequence[str]) -> str:
    return "[" + ", ".join(f'"{v}"' for v in values) + "]"


def campus_toml(
    *,
    door_features: Mapping[str, Sequence[str]],
    doors: Sequence[Mapping[str, str]],
    crosswalk_features: Mapping[str, Sequence[str]] | None = None,
    crosswalks: Sequence[Mapping[str, str]] = (),
    global_features: Mapping[str, Sequence[str]] | None = None,
    active_door: Sequence[str] = ("region", "state"),
    active_crosswalk: Sequence[str] = ("region", "traffic"),
) -> str:
    """A small campus file: offices in row 0, doors in row 1, crosswalks in row 3 (odd columns)."""
    crosswalk_features = crosswalk_features or {"region": ["r1"], "traffic": ["empty", "light", "busy"]}
    width = 2 * max(len(doors), len(crosswalks), 1) + 1
    door_row = ["D" if c % 2 == 1 and c // 2 < len(doors) else "X" for c in range(width)]
    cross_row = ["C" if c % 2 == 1 and c // 2 < len(crosswalks) else "X" for c in range(width)]
    grid = [["a"] + ["."] * (width - 2) + ["b"], door_row, ["."] * width, cross_row, ["."] * width]
    lines = ['name = "probe"', "grid = '''", *(" ".join(r) for r in grid), "'''", "[features.door]"]
    lines += [f"{k} = {_toml_list(v)}" for k, v in door_features.items()]
    lines.append("[features.crosswalk]")
    lines += [f"{k} = {_toml_list(v)}" for k, v in crosswalk_features.items()]
    if global_features:
        lines.append("[features.global]")
        lines += [f"{k} = {_toml_list(v)}" for k, v in global_features.items()]
    lines += ["[active]", f"door = {_toml_list(active_door)}", f"crosswalk = {_toml_list(active_crosswalk)}"]
    for row, obstacles in ((1, doors), (3, crosswalks)):
        for i, values in enumerate(obstacles):
            lines += ["[[obstacle]]", f"at = [{row}, {2 * i + 1}]"]
            lines += [f'{k} = "{v}"' for k, v in values.items()]
    return "\n".join(lines) + "\n"


def write_campus(tmp_path: Path, text: str) -> Campus:
    path = tmp_path / "campus.toml"
    path.write_text(text, encoding="utf-8")
    return load_campus(path)


def records_over_states(
    campus: Campus,
    operator: SimulatedOperator,
    n: int,
    rng: np.random.Generator,
    *,
    kind: str = "door",
    weights: Mapping[tuple[int, int], float] | None = None,
) -> list[FeedbackRecord]:
    """Feedback records at the obstacle states of ``kind`` of the complete-feature domain.

    States are drawn uniformly (or by the weight of their cell), levels uniformly from {1, 2}; the
    answers come from ``operator``.
    """
    domain = build_domain(campus, complete_features(campus))
    action = OBSTACLE_ACTION[kind]
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX[action])
    w = np.ones(len(states))
    if weights is not None:
        w = np.array([weights.get(domain.states[s][1:3], 1.0) for s in states])
    picks = rng.choice(states, size=n, p=w / w.sum())
    out = []
    for step, s in enumerate(picks):
        features = domain.features(int(s))
        level = int(rng.integers(1, 3))
        signal = operator.answer(action, level, features, rng)
        out.append(
            FeedbackRecord(
                record_id=FeedbackRecord.new_id("test", "r0", 0, step),
                robot="r0",
                operator=operator.id,
                episode=0,
                step=step,
                action=action,
                level=level,
                signal=signal.value,
                features=features,
            )
        )
    return out


def rule_operator(
    tmp_path: Path, campus: Campus, approve_door: str = "", approve_crosswalk: str = "", noise: float = 0.05
) -> SimulatedOperator:
    """An operator from a pool TOML written in the test (rules as TOML inline-array text)."""
    text = f'[[operator]]\nid = "op_test"\nnoise = {noise}\n[operator.approve]\n'
    if approve_door:
        text += f"door = {approve_door}\n"
    if approve_crosswalk:
        text += f"crosswalk = {approve_crosswalk}\n"
    path = tmp_path / "pool.toml"
    path.write_text(text, encoding="utf-8")
    return load_pool(path, campus).operators[0]


def ga2m_factory() -> GA2MProfile:
    return GA2MProfile(seed=11)


def counts_factory() -> CountsProfile:
    return CountsProfile()


def table_of(
    columns: Sequence[str],
    cardinality: Sequence[int],
    rows: Sequence[tuple[int, ...]],
    level: Sequence[int],
    yes: Sequence[bool],
    action: str = "open",
) -> FeedbackTable:
    n = len(rows)
    return FeedbackTable(
        action=action,
        columns=tuple(columns),
        cardinality=tuple(cardinality),
        codes=np.array(rows, dtype=np.int16).reshape(n, len(columns)),
        level=np.array(level, dtype=np.int8),
        yes=np.array(yes, dtype=bool),
        robot=np.array(["r"] * n, dtype=object),
        operator=np.array(["o"] * n, dtype=object),
        episode=np.zeros(n, dtype=np.int64),
    )


# -- settings, candidates, split -------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs", [{"m": 0}, {"delta": 0.0}, {"delta": 0.95}, {"k": 0}, {"alpha": 1.0}, {"train_fraction": 1.0}]
)
def test_settings_are_validated(kwargs: dict[str, float]) -> None:
    with pytest.raises(ConfigError):
        DiscoverySettings(**kwargs)


def test_candidates_are_every_inactive_feature_and_pair_globals_included() -> None:
    campus = load_campus("reference")
    domain = build_domain(campus)
    singles = [d for d in candidate_sets(domain, "door") if len(d) == 1]
    inactive = [f for f in campus.kind_features("door") if f not in active_features(domain, "door")]
    assert [d[0] for d in singles] == inactive
    assert set(campus.global_features) <= set(inactive)
    pairs = [d for d in candidate_sets(domain, "door") if len(d) == 2]
    assert len(pairs) == len(inactive) * (len(inactive) - 1) // 2
    assert candidate_sets(domain, "door", pairs=False) == singles
    for kind in ("door", "crosswalk"):
        for cand in candidate_sets(domain, kind):
            assert not set(cand) & set(active_features(domain, kind))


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


# -- the discrimination matrix ---------------------------------------------------------------------


def test_discrimination_scores_by_hand() -> None:
    # rows (x, z, level, yes) -> signals: approve, disapprove, none, none; "override" is never observed.
    table = table_of(("x", "z"), (2, 2), [(0, 0), (0, 1), (0, 0), (1, 1)], [1, 1, 2, 2], [True, False, True, True])
    scores = discrimination_scores(table, np.arange(4), [("x",), ("z",), ("x", "z")])
    # x = 0 indicator [1,1,1,0]: corr with approve = (1/4 - 3/4*1/4) / (sqrt(3/16) sqrt(3/16)) = 1/3, the
    # same with disapprove, and with none = (1/4 - 3/4*1/2) / (sqrt(3/16) * 1/2) = -1/sqrt(3); the row max is
    # 1/sqrt(3); x = 1 is the complement (same magnitudes). Score = (2/sqrt(3)) / 2.
    # z = 0 indicator [1,0,1,0]: approve (1/4 - 1/8) / (1/2 sqrt(3/16)) = 1/sqrt(3), disapprove -1/sqrt(3),
    # none 0; z = 1 is the complement. Score = 1/sqrt(3).
    # (x, z): values (0,0) = [1,0,1,0] -> 1/sqrt(3); (0,1) = [0,1,0,0] = the disapprove indicator -> 1;
    # (1,1) = [0,0,0,1]: none (1/4 - 1/8) / (sqrt(3/16) 1/2) = 1/sqrt(3). Score = (1 + 2/sqrt(3)) / 3.
    r3 = 1 / math.sqrt(3)
    np.testing.assert_allclose(scores, [r3, r3, (1 + 2 * r3) / 3], rtol=1e-12)


def test_constant_or_empty_candidates_score_zero_without_nan() -> None:
    table = table_of(("x", "z"), (2, 3), [(0, 2)] * 5, [1, 1, 2, 2, 1], [True, False, True, False, True])
    scores = discrimination_scores(table, np.arange(5), [("x",), ("z",), ("x", "z")])
    np.testing.assert_array_equal(scores, [0.0, 0.0, 0.0])
    empty = discrimination_scores(table, np.array([], dtype=np.int64), [("x",)])
    np.testing.assert_array_equal(empty, [0.0])


def test_ranking_prefers_fewer_values_on_ties() -> None:
    # A pair has more values than either of its features (the product of their cardinalities).
    ranked = rank_candidates([("a", "b"), ("b",), ("a",)], np.array([0.5, 0.5, 0.2]), values=[6, 2, 3])
    assert [d for d, _ in ranked] == [("b",), ("a", "b"), ("a",)]


def test_context_counts_and_indiscriminate_states_thresholds(tmp_path: Path) -> None:
    campus = write_campus(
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


def test_causal_feature_beats_a_highly_correlated_distractor(tmp_path: Path) -> None:
    # alpha decides; beta agrees with alpha on 8 of the 10 doors.
    alpha = ["on"] * 5 + ["off"] * 5
    beta = ["on"] * 4 + ["off"] + ["on"] + ["off"] * 4
    campus = write_campus(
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
    result = discover(log, domain, ga2m_factory, np.random.default_rng(3), DiscoverySettings(k=1))
    assert result.accepted, result.reason
    assert result.features == ("alpha",)
    assert result.feature_kinds == ("door",)
    scores = dict(result.candidates)
    assert scores[("alpha",)] > scores[("beta",)] > 0
    assert result.gain >= 0.1
    assert result.accuracy_new > 0.9
    assert apply(domain.active, result, campus)["door"] == ("region", "alpha", "state")


def region_trap_campus(tmp_path: Path) -> tuple[Campus, SimulatedOperator, dict[tuple[int, int], float]]:
    """Region A: alpha decides and beta equals alpha (a perfect tie); region B: gamma decides.

    In B the rare gamma-off door B0 and one gamma-on door B1 are the only beta-off doors, so refining B by
    beta creates a 50/50 context, while alpha (independent of gamma in B) keeps both halves > 90% yes.
    Among single features the tie in A goes to beta whatever the declaration order: given the active
    features, beta predicts the training rows slightly better than alpha (leave-one-out), as its B0/B1
    context gets part of B0's answers right.
    """
    doors = [{"region": "A", "beta": v, "alpha": v, "gamma": "on"} for v in ("on", "on", "off", "off")] + [
        {
            "region": "B",
            "beta": "off" if i < 2 else "on",
            "alpha": "off" if i < 12 else "on",
            "gamma": "off" if i == 0 else "on",
        }
        for i in range(20)
    ]
    campus = write_campus(
        tmp_path,
        campus_toml(
            door_features={
                "region": ["A", "B"],
                "beta": ["on", "off"],
                "alpha": ["on", "off"],
                "gamma": ["on", "off"],
                "state": ["closed", "open"],
            },
            doors=doors,
        ),
    )
    operator = rule_operator(
        tmp_path,
        campus,
        approve_door='[{ region = ["A"], alpha = ["on"] }, { region = ["B"], gamma = ["on"] }]',
        noise=0.0,
    )
    # Cells: A doors at columns 1, 3, 5, 7; B0 at column 9, B1 at 11. A holds half the rows, B0 and B1 3% of B.
    weights = {(1, 2 * i + 1): 1.0 / 4 for i in range(4)}
    weights.update({(1, 9): 0.03, (1, 11): 0.03})
    weights.update({(1, 2 * i + 1): 0.94 / 18 for i in range(6, 24)})
    return campus, operator, weights


#: The cells of B0 and B1, the only doors whose refined (region B, beta off) context is 50/50.
BETA_OFF_B_CELLS = {(1, 9), (1, 11)}


def states_at(domain: DomainModel, cells: set[tuple[int, int]]) -> list[int]:
    return [int(s) for s in np.flatnonzero(domain.obstacle_action >= 0) if domain.states[s][1:3] in cells]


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
    campus = write_campus(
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


# -- generic over campus feature spaces ------------------------------------------------------------


def test_discovers_a_door_feature_the_default_campuses_do_not_have(tmp_path: Path) -> None:
    sensors = ["ok", "faulty", "ok", "faulty", "ok", "faulty"]
    paint = ["red", "blue", "red", "blue", "blue", "red"]
    campus = write_campus(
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
    campus = write_campus(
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
    assert result.feature_kinds == ("global",)
    assert result.action == "cross"
    new_active = apply(domain.active, result, campus)
    assert new_active["global"] == ("weather",)
    assert new_active["crosswalk"] == domain.active["crosswalk"]
    assert build_domain(campus, new_active).n_states == 2 * domain.n_states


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
    alpha = ["on"] * 5 + ["off"] * 5
    beta = ["on"] * 4 + ["off"] + ["on"] + ["off"] * 4
    campus = write_campus(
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
    settings = DiscoverySettings(k=3, parsimony=True)
    result = discover(log, domain, counts_factory, np.random.default_rng(3), settings)
    assert result.accepted, result.reason
    assert result.features == ("alpha",)
    evaluated = dict(result.evaluated)
    assert ("alpha",) in evaluated


def test_a_pair_the_human_really_needs_is_kept(tmp_path: Path) -> None:
    """Approval needs alpha AND gamma: neither alone comes within alpha of the pair, so the pair is added."""
    values = [("on", "on"), ("on", "off"), ("off", "on"), ("off", "off")] * 3
    campus = write_campus(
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
