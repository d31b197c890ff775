"""The built-in campuses match the reference statistics of domain.md section 3.

``small`` and ``large`` are the project's own maps; ``reference`` is the converted pyCAS campus. The
figures asserted here are the design targets: door counts per building / size / mechanism, the one
building whose door colour follows size exactly (a distractor), street type agreeing with visibility
but for one crosswalk (a distractor), the number of domain states, and that every office can reach
every other office through the domain model.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
from campus_files import write_campus

import multicas.campus as campus_module
from multicas.campus import Campus, Obstacle, load_campus
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.ssp import SSP
from multicas.types import CROSS
from operators.pool import load_pool

#: (building, size, mechanism) -> number of doors; identical for the reference and the large campus.
LARGE_DOORS: dict[tuple[str, str, str], int] = {
    ("b1", "small", "pull"): 6,
    ("b1", "small", "push"): 3,
    ("b1", "medium", "push"): 2,
    ("b1", "large", "push"): 2,
    ("b2", "small", "pull"): 4,
    ("b2", "small", "push"): 1,
    ("b2", "medium", "push"): 1,
    ("b2", "large", "push"): 2,
    ("b3", "small", "pull"): 11,
    ("b3", "small", "push"): 3,
    ("b3", "medium", "push"): 2,
    ("b3", "large", "push"): 4,
}
SMALL_DOORS = {key: n for key, n in LARGE_DOORS.items() if key[0] != "b3"}

#: Exact domain-state counts (free cells + offices + 12 per crosswalk + 8 per door).
EXACT_STATES = {"small": 354, "large": 836, "reference": 836}
#: Reference figures of domain.md section 3: "about 354" / "about 836".
REFERENCE_STATES = {"small": 354, "large": 836}


@pytest.fixture(scope="module", params=["small", "large"])
def own(request: pytest.FixtureRequest) -> Campus:
    """One of the project's own campuses."""
    return load_campus(request.param)


def doors(campus: Campus) -> list[Obstacle]:
    """The door obstacles of ``campus``."""
    return [o for o in campus.obstacles.values() if o.kind == "door"]


def crosswalks(campus: Campus) -> list[Obstacle]:
    """The crosswalk obstacles of ``campus``."""
    return [o for o in campus.obstacles.values() if o.kind == "crosswalk"]


def is_bijective(pairs: Iterable[tuple[str, str]]) -> bool:
    """True when the observed (x, y) pairs define a one-to-one map between the x and y values seen."""
    pairs = set(pairs)
    return len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})


def min_bijection_mismatch(pairs: list[tuple[str, str]], xs: tuple[str, ...], ys: tuple[str, ...]) -> int:
    """The fewest pairs that disagree with some one-to-one map xs -> ys."""
    best = len(pairs)
    for perm in itertools.permutations(ys, len(xs)):
        mapping = dict(zip(xs, perm, strict=True))
        best = min(best, sum(mapping[x] != y for x, y in pairs))
    return best


def unreachable_office_pairs(campus: Campus) -> list[tuple[str, str]]:
    """(start, goal) office pairs for which no policy of the domain model reaches the goal from the start."""
    domain = build_domain(campus)
    missing: list[tuple[str, str]] = []
    for goal, goal_cell in campus.offices.items():
        reach = SSP(
            transitions=domain.transitions,
            costs=domain.costs,
            goals=domain.goal_states(*goal_cell),
            start=domain.cell_state(*goal_cell),
        ).can_reach_goal()
        missing.extend((start, goal) for start, cell in campus.offices.items() if not reach[domain.cell_state(*cell)])
    return missing


# --- the project's own campuses -------------------------------------------------------------------


def test_grid_size_and_offices(own: Campus) -> None:
    expected = {"small": ((14, 26), "abcdefghij"), "large": ((34, 26), "abcdefghijklmnopqrstu")}
    shape, letters = expected[own.name]
    assert (own.height, own.width) == shape
    assert "".join(sorted(own.offices)) == letters


def test_door_counts_per_building_size_and_mechanism(own: Campus) -> None:
    counts = Counter((d.features["region"], d.features["size"], d.features["mechanism"]) for d in doors(own))
    assert dict(counts) == (LARGE_DOORS if own.name == "large" else SMALL_DOORS)
    sizes = Counter(d.features["size"] for d in doors(own))
    if own.name == "large":
        assert len(doors(own)) == 41
        assert dict(sizes) == {"small": 28, "medium": 5, "large": 8}
        assert Counter(d.features["region"] for d in doors(own)) == {"b1": 13, "b2": 8, "b3": 20}
    else:
        assert len(doors(own)) == 21
        assert Counter(d.features["region"] for d in doors(own)) == {"b1": 13, "b2": 8}
    assert all(d.features["size"] == "small" for d in doors(own) if d.features["mechanism"] == "pull")


def test_feature_space_and_initial_active_features(own: Campus) -> None:
    regions = ("b1", "b2", "b3") if own.name == "large" else ("b1", "b2")
    assert dict(own.features["door"]) == {
        "region": regions,
        "size": ("small", "medium", "large"),
        "color": ("black", "blue", "brown", "red"),
        "mechanism": ("pull", "push"),
        "state": ("closed", "open"),
    }
    assert dict(own.features["crosswalk"]) == {
        "region": ("r1", "r2") if own.name == "large" else ("r1",),
        "visibility": ("low", "high"),
        "street": ("one_way", "two_way"),
        "traffic": ("empty", "light", "busy"),
    }
    assert dict(own.global_features) == {"time_of_day": ("morning", "midday", "afternoon")}
    assert dict(own.active) == {"door": ("region", "state"), "crosswalk": ("region", "traffic"), "global": ()}
    assert own.description
    assert own.attribution


def test_crosswalks_per_region_with_one_low_and_one_high(own: Campus) -> None:
    expected = {"r1": 2, "r2": 2} if own.name == "large" else {"r1": 2}
    assert Counter(c.features["region"] for c in crosswalks(own)) == expected
    for region in expected:
        assert sorted(c.features["visibility"] for c in crosswalks(own) if c.features["region"] == region) == [
            "high",
            "low",
        ]


def test_street_agrees_with_visibility_but_for_exactly_one_crosswalk(own: Campus) -> None:
    pairs = [(c.features["visibility"], c.features["street"]) for c in crosswalks(own)]
    assert min_bijection_mismatch(pairs, ("low", "high"), ("one_way", "two_way")) == 1
    if own.name == "large":
        # The disagreeing crosswalk lies in r1, so on the small campus street is constant (no confound).
        assert Counter(pairs) == {("low", "one_way"): 2, ("high", "two_way"): 1, ("high", "one_way"): 1}


def test_colour_follows_size_exactly_in_one_building_only(own: Campus) -> None:
    per_building = {
        region: is_bijective(
            (d.features["size"], d.features["color"]) for d in doors(own) if d.features["region"] == region
        )
        for region in own.features["door"]["region"]
    }
    assert [r for r, exact in per_building.items() if exact] == ["b1"]
    b1 = {(d.features["size"], d.features["color"]) for d in doors(own) if d.features["region"] == "b1"}
    assert b1 == {("small", "brown"), ("medium", "black"), ("large", "blue")}
    assert not is_bijective((d.features["size"], d.features["color"]) for d in doors(own))


def test_colour_is_correlated_with_size_elsewhere(own: Campus) -> None:
    """Outside b1 the most common colour of each size still covers most doors of that size."""
    others = [d for d in doors(own) if d.features["region"] != "b1"]
    for size in ("small", "medium", "large"):
        colours = Counter(d.features["color"] for d in others if d.features["size"] == size)
        assert colours.most_common(1)[0][1] / sum(colours.values()) >= 0.4


def test_domain_state_count(own: Campus) -> None:
    domain = build_domain(own)
    assert domain.n_states == EXACT_STATES[own.name]
    assert abs(domain.n_states - REFERENCE_STATES[own.name]) <= 5
    n_free = sum(t == "." for row in own.grid for t in row)
    assert domain.n_states == n_free + len(own.offices) + 12 * len(crosswalks(own)) + 8 * len(doors(own))
    # Closed doors (4 headings) and crosswalks (4 headings x 3 traffic values).
    assert len(domain.obstacle_states) == 4 * len(doors(own)) + 12 * len(crosswalks(own))


def test_every_office_reaches_every_other_office(own: Campus) -> None:
    assert unreachable_office_pairs(own) == []


def test_small_is_the_top_half_of_large() -> None:
    small, large = load_campus("small"), load_campus("large")
    assert small.grid == large.grid[: small.height]
    assert {at: (o.kind, dict(o.features)) for at, o in small.obstacles.items()} == {
        at: (o.kind, dict(o.features)) for at, o in large.obstacles.items() if at[0] < small.height
    }
    assert dict(small.offices) == {k: v for k, v in large.offices.items() if v[0] < small.height}


def test_roads_are_crossable_only_at_crosswalks() -> None:
    """Blocking the crosswalks of the large campus cuts the two sides of the r1 road and the two halves."""
    large = load_campus("large")
    domain = build_domain(large)
    goal = large.offices["a"]  # b2, west of the r1 road and north of the r2 road
    reach = SSP(
        transitions=domain.transitions, costs=domain.costs, goals=domain.goal_states(*goal), start=0
    ).can_reach_goal()
    crosswalk_states = [i for i in range(domain.n_states) if domain.kind(i) == "crosswalk"]
    assert reach[crosswalk_states].all()
    # Remove the cross action: only b2's offices stay connected to office a.
    allowed = np.ones(domain.costs.shape, dtype=bool)
    allowed[crosswalk_states, CROSS] = False
    cut = SSP(
        transitions=domain.transitions,
        costs=domain.costs,
        goals=domain.goal_states(*goal),
        start=0,
        allowed=allowed,
    ).can_reach_goal()
    connected = sorted(name for name, cell in large.offices.items() if cut[domain.cell_state(*cell)])
    assert connected == ["a", "b", "c", "d"]


def test_the_paper_rule_has_both_outcomes(own: Campus) -> None:
    """The paper's human approves only small push doors and b1's medium doors (9 of 41 doors on large)."""
    operator = load_pool("paper", own).operators[0]
    approved = sum(operator.approves("open", dict(d.features)) for d in doors(own))
    assert approved == (3 + 2 + 1 + 3 if own.name == "large" else 3 + 2 + 1)


def test_the_reachability_check_is_not_vacuous(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A campus with an office behind a door that opens onto a wall is caught: the loader refuses it (one
    line naming the grid line and the office), and the domain-level check finds the same pairs when the
    loader's check is switched off."""
    text = '''
grid = """
a . . X
X X D X
X X X X
X b X X
"""
[features.door]
region = ["b1"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
traffic = ["empty", "light", "busy"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
[[obstacle]]
at = [1, 2]
region = "b1"
'''
    path = write_campus(tmp_path, text, "sealed.toml")
    with pytest.raises(ConfigError, match=r"sealed.toml: grid line 4: office 'b' at \[3, 1\] cannot be reached"):
        load_campus(path)
    monkeypatch.setattr(campus_module, "check_reachable", lambda *args: None)
    assert sorted(unreachable_office_pairs(load_campus(path))) == [("a", "b"), ("b", "a")]


# --- every campus ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["small", "large", "reference"])
def test_pools_validate_against_every_campus(name: str) -> None:
    campus = load_campus(name)
    assert load_pool("paper", campus).ids == ("op_paper",)
    assert len(load_pool("default", campus).ids) == 3


# --- the converted reference campus ---------------------------------------------------------------


def test_reference_published_numbers(reference_campus: Campus) -> None:
    domain = build_domain(reference_campus)
    assert domain.n_states == 836
    assert len(domain.obstacle_states) == 212
    assert len(doors(reference_campus)) == 41
    assert len(crosswalks(reference_campus)) == 4
    assert len(reference_campus.offices) == 21
    counts = Counter(
        (d.features["region"], d.features["size"], d.features["mechanism"]) for d in doors(reference_campus)
    )
    assert dict(counts) == LARGE_DOORS


def test_reference_offices_are_all_connected(reference_campus: Campus) -> None:
    assert unreachable_office_pairs(reference_campus) == []
