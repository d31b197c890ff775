"""Tests of operators.pool: pool-file errors and the semantics of the simulated operator.

The simulated operator approves (level 1) / does not override (level 2) when any clause of its DNF rule
matches; with probability ``noise`` its answer is uniform over the level's two signals, so
``P(yes) = (1 - noise) * rule + noise / 2``.
"""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from types import MappingProxyType

import pytest

from multicas.campus import Campus, load_campus
from multicas.errors import ConfigError
from multicas.types import Signal
from operators.pool import OperatorPool, SimulatedOperator, load_pool, true_feedback

POOL = """
[pool]
assignment = "fixed"

[[operator]]
id = "op_one"
noise = 0.1
response_steps = 2
robots = [0, 2]

[operator.approve]
door = [{ mechanism = ["push"], size = ["small"] }]
crosswalk = [{ traffic = "empty" }]

[[operator]]
id = "op_two"
description = "no rules: approves everything"
"""


@pytest.fixture(scope="module")
def large() -> Campus:
    """The large campus (door regions b1-b3, crosswalk regions r1-r2)."""
    return load_campus("large")


def write(tmp_path: Path, text: str) -> Path:
    """Write a pool file."""
    path = tmp_path / "pool.toml"
    path.write_text(text, encoding="utf-8")
    return path


def pool_error(tmp_path: Path, campus: Campus, old: str, new: str) -> str:
    """POOL with ``old`` (occurring once) replaced by ``new``: expect a one-line ConfigError naming the file."""
    assert POOL.count(old) == 1, f"test set-up: {old!r} must occur exactly once"
    path = write(tmp_path, POOL.replace(old, new))
    with pytest.raises(ConfigError) as info:
        load_pool(path, campus)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: "), message
    return message.removeprefix(f"{path}: ")


def op(rules: dict[str, list[dict[str, list[str]]]], noise: float = 0.05) -> SimulatedOperator:
    """An operator built in code, with clauses given as feature -> values lists."""
    parsed = {
        kind: tuple(MappingProxyType({f: frozenset(v) for f, v in clause.items()}) for clause in clauses)
        for kind, clauses in rules.items()
    }
    return SimulatedOperator(id="op_test", noise=noise, rules=MappingProxyType(parsed))


# --- loading --------------------------------------------------------------------------------------


def test_pool_file_loads(tmp_path: Path, large: Campus) -> None:
    pool = load_pool(write(tmp_path, POOL), large)
    assert pool.ids == ("op_one", "op_two")
    assert pool.assignment == "fixed"
    one, two = pool.operators
    assert (one.noise, one.response_steps, one.robots) == (0.1, 2, (0, 2))
    assert (two.noise, two.response_steps, two.robots, dict(two.rules)) == (0.05, 1, (), {})
    assert one.rules["crosswalk"][0]["traffic"] == frozenset({"empty"})  # a single string is a one-value list
    assert pool.fixed_operator(2) is one
    assert pool.fixed_operator(1) is two  # not listed: round robin over the pool
    assert pool.get("op_two") is two
    with pytest.raises(KeyError):
        pool.get("op_three")


def exactly(message: str) -> str:
    return re.escape(message)


def starting(prefix: str) -> str:
    return re.escape(prefix) + ".*"


#: The line of POOL that the TOML syntax error case breaks.
OP_TWO_LINE = POOL.splitlines().index('id = "op_two"') + 1

#: id -> (text of POOL, its replacement, a pattern for the message after "<file>: ", the campus).
POOL_ERRORS: dict[str, tuple[str, str, str, str]] = {
    "unknown_feature": (
        'size = ["small"]',
        'weight = ["light"]',
        exactly("operator op_one.approve.door[0].weight: unknown feature 'weight' for doors on large"),
        "large",
    ),
    "feature_of_the_other_kind": (
        'traffic = "empty"',
        'size = "small"',
        exactly("operator op_one.approve.crosswalk[0].size: unknown feature 'size' for crosswalks on large"),
        "large",
    ),
    "unknown_value": (
        'size = ["small"]',
        'size = ["small", "huge"]',
        starting("operator op_one.approve.door[0].size: unknown value 'huge' (allowed: "),
        "large",
    ),
    "value_unknown_on_a_smaller_campus": (
        'size = ["small"]',
        'region = ["b3"]',
        starting("operator op_one.approve.door[0].region: unknown value 'b3'"),
        "small",
    ),
    "unknown_kind": (
        "door = [",
        "window = [",
        exactly("operator op_one.approve.window: unknown obstacle kind (allowed: door, crosswalk)"),
        "large",
    ),
    "empty_clause": (
        '[{ traffic = "empty" }]',
        "[{}]",
        exactly("operator op_one.approve.crosswalk[0]: expected a non-empty table feature = [values]"),
        "large",
    ),
    "duplicate_id": ('id = "op_two"', 'id = "op_one"', exactly("operator[1].id: duplicate id 'op_one'"), "large"),
    "bad_id": (
        'id = "op_two"',
        'id = "Op-Two"',
        exactly("operator[1].id: expected a lower-case id of letters, digits and _"),
        "large",
    ),
    **{
        f"bad_noise={noise}": (
            "noise = 0.1",
            f"noise = {noise}",
            exactly("operator op_one.noise: expected a number in [0, 1]"),
            "large",
        )
        for noise in ["1.5", "-0.1", '"low"', "true"]
    },
    "bad_response_steps": (
        "response_steps = 2",
        "response_steps = -1",
        exactly("operator op_one.response_steps: expected an integer >= 0"),
        "large",
    ),
    "unknown_assignment_policy": (
        'assignment = "fixed"',
        'assignment = "lottery"',
        exactly("pool.assignment: unknown policy 'lottery' (allowed: round_robin, least_busy, fixed)"),
        "large",
    ),
    "unknown_operator_key": (
        "response_steps = 2",
        "response_steps = 2\npatience = 3",
        exactly("operator[0].patience: unknown key"),
        "large",
    ),
    "unknown_top_level_key": ("[pool]", "mood = 1\n[pool]", exactly("top level: unknown key 'mood'"), "large"),
    "toml_syntax_error": ('id = "op_two"', 'id = "op_two', rf".*{re.escape(f'(at line {OP_TWO_LINE}, ')}.*", "large"),
}


@pytest.mark.parametrize("case", list(POOL_ERRORS))
def test_a_broken_pool_file_is_one_line_naming_the_place(tmp_path: Path, large: Campus, case: str) -> None:
    old, new, expected, campus = POOL_ERRORS[case]
    message = pool_error(tmp_path, large if campus == "large" else load_campus(campus), old, new)
    assert re.fullmatch(expected, message), message


def test_no_operator(tmp_path: Path, large: Campus) -> None:
    path = write(tmp_path, '[pool]\nassignment = "round_robin"\n')
    with pytest.raises(ConfigError, match=r": operator: needs at least one \[\[operator\]\] table$"):
        load_pool(path, large)


def test_non_existent_file(tmp_path: Path, large: Campus) -> None:
    path = tmp_path / "nowhere.toml"
    with pytest.raises(ConfigError) as info:
        load_pool(path, large)
    assert str(info.value) == f"{path}: no such pool file (built-in pools: paper, default)"


def test_operator_and_pool_validate_themselves() -> None:
    with pytest.raises(ConfigError, match="noise must lie in"):
        SimulatedOperator(id="op_x", noise=1.5)
    with pytest.raises(ConfigError, match="response_steps"):
        SimulatedOperator(id="op_x", response_steps=-1)
    with pytest.raises(ConfigError, match="unknown policy 'lottery'"):
        OperatorPool(operators=(SimulatedOperator(id="op_x"),), assignment="lottery")
    with pytest.raises(ConfigError, match="no"):
        OperatorPool(operators=())


# --- semantics of the simulated operator ----------------------------------------------------------


def test_dnf_rule() -> None:
    rule = op({"door": [{"mechanism": ["push"], "size": ["small"]}, {"size": ["medium"], "region": ["b1", "b2"]}]})
    assert rule.approves("open", {"mechanism": "push", "size": "small", "region": "b3"})  # clause 1
    assert rule.approves("open", {"mechanism": "pull", "size": "medium", "region": "b2"})  # clause 2
    assert not rule.approves("open", {"mechanism": "pull", "size": "small", "region": "b1"})  # neither
    assert not rule.approves("open", {"mechanism": "push", "size": "medium", "region": "b3"})
    assert not rule.approves("open", {"size": "small"})  # a feature the clause names is missing
    assert rule.approves("cross", {"traffic": "busy"})  # no crosswalk rules: always approved
    assert rule.approves("north", {})  # not an obstacle action
    assert not op({"door": []}).approves("open", {"size": "small"})  # no clause can match


@pytest.mark.parametrize("noise", [0.0, 0.05, 0.3, 1.0])
def test_p_yes(noise: float) -> None:
    rule = op({"crosswalk": [{"traffic": ["empty"]}]}, noise=noise)
    assert rule.p_yes("cross", {"traffic": "empty"}) == pytest.approx(1 - noise / 2)
    assert rule.p_yes("cross", {"traffic": "busy"}) == pytest.approx(noise / 2)
    assert rule.p_yes("wait", {}) == pytest.approx(1 - noise / 2)
    features = [{"traffic": "empty"}, {"traffic": "light"}]
    assert true_feedback(rule, features, ["cross", "cross"]).tolist() == pytest.approx([1 - noise / 2, noise / 2])


def test_signals_per_level() -> None:
    rule = op({"door": [{"size": ["small"]}]}, noise=0.0)
    kwargs = {"seed": 3, "robot": 0, "episode": 0, "step": 0, "action": "open"}
    assert rule.answer_for(level=1, features={"size": "small"}, **kwargs) is Signal.APPROVE
    assert rule.answer_for(level=1, features={"size": "large"}, **kwargs) is Signal.DISAPPROVE
    assert rule.answer_for(level=2, features={"size": "small"}, **kwargs) is Signal.NONE
    assert rule.answer_for(level=2, features={"size": "large"}, **kwargs) is Signal.OVERRIDE
    noisy = op({"door": [{"size": ["small"]}]}, noise=1.0)
    for level, signals in ((1, {Signal.APPROVE, Signal.DISAPPROVE}), (2, {Signal.NONE, Signal.OVERRIDE})):
        seen = {
            noisy.answer_for(seed=3, robot=0, episode=0, step=t, action="open", level=level, features={"size": "small"})
            for t in range(50)
        }
        assert seen == signals


def test_answer_is_deterministic_per_key() -> None:
    rule = op({"door": [{"size": ["small"]}]}, noise=0.5)
    features = {"size": "small"}

    def answers(seed: int, robot: int, episode: int) -> list[Signal]:
        return [
            rule.answer_for(seed=seed, robot=robot, episode=episode, step=t, action="open", level=1, features=features)
            for t in range(200)
        ]

    first = answers(7, 1, 4)
    assert answers(7, 1, 4) == first  # same key, same answers, whatever happened in between
    assert answers(8, 1, 4) != first
    assert answers(7, 2, 4) != first
    assert answers(7, 1, 5) != first
    other = SimulatedOperator(id="op_other", noise=0.5, rules=rule.rules)
    assert [
        other.answer_for(seed=7, robot=1, episode=4, step=t, action="open", level=1, features=features)
        for t in range(200)
    ] != first  # the operator id is part of the key


@pytest.mark.parametrize(("noise", "size", "level"), [(0.05, "large", 1), (0.3, "small", 2), (0.3, "large", 1)])
def test_empirical_yes_rate_matches_p_yes(noise: float, size: str, level: int) -> None:
    rule = op({"door": [{"size": ["small"]}]}, noise=noise)
    features = {"size": size}
    n = 4000
    yes = sum(
        rule.answer_for(seed=11, robot=0, episode=e, step=t, action="open", level=level, features=features).is_yes
        for e in range(4)
        for t in range(n // 4)
    )
    p = rule.p_yes("open", features)
    assert abs(yes / n - p) <= 3 * math.sqrt(p * (1 - p) / n)


# --- the paper's human (domain.md section 4) ------------------------------------------------------


@pytest.mark.parametrize("campus_name", ["small", "large", "reference"])
def test_paper_pool_encodes_the_paper_rule(campus_name: str) -> None:
    campus = load_campus(campus_name)
    pool = load_pool("paper", campus)
    assert pool.ids == ("op_paper",)
    human = pool.operators[0]
    assert human.noise == 0.05
    door, crosswalk = campus.features["door"], campus.features["crosswalk"]
    times = campus.global_features["time_of_day"]
    for region, size, mechanism, color, state, time in itertools.product(
        door["region"], door["size"], door["mechanism"], door["color"], door["state"], times
    ):
        features = {
            "region": region,
            "size": size,
            "mechanism": mechanism,
            "color": color,
            "state": state,
            "time_of_day": time,
        }
        expected = mechanism == "push" and (size == "small" or (size == "medium" and region == "b1"))
        assert human.approves("open", features) is expected, features
    for region, visibility, street, traffic, time in itertools.product(
        crosswalk["region"], crosswalk["visibility"], crosswalk["street"], crosswalk["traffic"], times
    ):
        features = {
            "region": region,
            "visibility": visibility,
            "street": street,
            "traffic": traffic,
            "time_of_day": time,
        }
        expected = traffic == "empty" or (traffic == "light" and visibility == "high")
        assert human.approves("cross", features) is expected, features


def test_default_pool() -> None:
    pool = load_pool("default", load_campus("large"))
    assert pool.ids == ("op_paper", "op_cautious", "op_daytime")
    assert pool.assignment == "round_robin"
    daytime = pool.get("op_daytime")
    assert not daytime.approves("cross", {"traffic": "empty", "visibility": "high", "time_of_day": "midday"})
    assert daytime.approves("cross", {"traffic": "empty", "visibility": "low", "time_of_day": "morning"})


# --- populations (count = N) ----------------------------------------------------------------------

POPULATION = """
[[operator]]
id = "crowd"
count = 4
noise = [0.02, 0.08]
response_steps = 2
[operator.approve]
door = [{ mechanism = ["push"] }]

[[operator]]
id = "loner"
noise = 0.1
"""


def test_a_population_is_written_out_as_its_members(tmp_path: Path, large: Campus) -> None:
    pool = load_pool(write(tmp_path, POPULATION), large)
    assert pool.ids == ("crowd_1", "crowd_2", "crowd_3", "crowd_4", "loner")
    assert [op.noise for op in pool.operators[:4]] == pytest.approx([0.02, 0.04, 0.06, 0.08])
    assert {op.response_steps for op in pool.operators[:4]} == {2}
    assert all(op.rules["door"][0]["mechanism"] == frozenset({"push"}) for op in pool.operators[:4])
    assert pool.operators[4].noise == 0.1


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("count = 4", "count = 0", "operator[0].count: expected an integer from 1 to 1000"),
        ("count = 4", 'count = "four"', "operator[0].count: expected an integer from 1 to 1000"),
        (
            "noise = [0.02, 0.08]",
            "noise = [0.08, 0.02]",
            "operator[0].noise: expected [low, high] with 0 <= low <= high <= 1",
        ),
        (
            "noise = [0.02, 0.08]",
            "noise = [0.02]",
            "operator[0].noise: expected [low, high] with 0 <= low <= high <= 1",
        ),
        (
            "count = 4",
            "robots = [0]\ncount = 4",
            "operator[0].robots: not allowed with count (list that operator on its own)",
        ),
        ("noise = 0.1", "noise = [0.1, 0.2]", "operator[1].noise: a noise range [low, high] needs count"),
        ('id = "crowd"', 'id = "Crowd"', "operator[0].id: expected a lower-case id of letters, digits and _"),
    ],
)
def test_bad_populations_are_one_line_errors(tmp_path: Path, large: Campus, old: str, new: str, expected: str) -> None:
    path = write(tmp_path, POPULATION.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_pool(path, large)
    assert str(info.value) == f"{path}: {expected}"
