"""Tests of multicas.domain: state space, the campus physics in T, tau, global contexts and projection."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from multicas.campus import Campus
from multicas.domain import NO_HEADING, DomainModel, build_domain, complete_features, most_likely_outcome
from multicas.errors import ConfigError
from multicas.types import ACTION_INDEX, CROSS, N_ACTIONS, OPEN, WAIT

EAST, SOUTH, WEST, NORTH = ACTION_INDEX["east"], ACTION_INDEX["south"], ACTION_INDEX["west"], ACTION_INDEX["north"]


def row(domain: DomainModel, state: int, action: int, human: bool = False) -> dict[int, float]:
    """The successor distribution of (state, action) as {state: probability}."""
    matrix = domain.human_transitions if human else domain.transitions
    r = matrix.getrow(state * N_ACTIONS + action)
    return {int(c): float(p) for c, p in zip(r.indices, r.data, strict=True)}


def key(domain: DomainModel, r: int, c: int, heading: int = NO_HEADING, dyn: str = "") -> int:
    return domain.index[((), r, c, heading, dyn)]


def test_reference_state_counts(reference_campus: Campus) -> None:
    domain = build_domain(reference_campus)
    assert domain.n_states == 836
    assert len(domain.obstacle_states) == 212
    doors = [o for o in reference_campus.obstacles.values() if o.kind == "door"]
    crosswalks = [o for o in reference_campus.obstacles.values() if o.kind == "crosswalk"]
    assert (len(doors), len(crosswalks)) == (41, 4)
    # Closed doors: 4 headings each; crosswalks: 4 headings x 3 traffic values.
    assert (domain.obstacle_action == OPEN).sum() == 41 * 4
    assert (domain.obstacle_action == CROSS).sum() == 4 * 12
    assert domain.flagged.sum() == 212
    assert domain.transitions.shape == (836 * N_ACTIONS, 836)
    np.testing.assert_allclose(np.asarray(domain.transitions.sum(axis=1)).ravel(), 1.0)
    np.testing.assert_allclose(np.asarray(domain.human_transitions.sum(axis=1)).ravel(), 1.0)
    assert (domain.costs == 1.0).all()


def test_tiny_state_counts(tiny_campus: Campus) -> None:
    domain = build_domain(tiny_campus)
    # 4 free cells + 4 offices + 2 doors x 4 headings x 2 + 2 crosswalks x 4 headings x 3.
    assert domain.n_states == 4 + 4 + 16 + 24
    assert len(domain.obstacle_states) == 8 + 24
    assert domain.contexts == ((),)


def test_door_blocks_the_move_in_its_heading_until_open(tiny_campus: Campus) -> None:
    d = build_domain(tiny_campus)
    closed, opened = key(d, 0, 2, EAST, "closed"), key(d, 0, 2, EAST, "open")
    assert row(d, key(d, 0, 1), EAST) == {closed: 1.0}  # the robot assumes a door it reaches is closed
    assert row(d, closed, EAST) == {closed: 1.0}  # blocked
    assert row(d, closed, OPEN) == {opened: 1.0}
    assert row(d, opened, EAST) == {key(d, 0, 3): 1.0}
    assert row(d, opened, OPEN) == {opened: 1.0}  # opening an open door is a no-op
    assert row(d, closed, WEST) == {key(d, 0, 1): 1.0}  # going back is always possible
    assert row(d, closed, CROSS) == {closed: 1.0}
    assert d.obstacle_action[closed] == OPEN
    assert d.obstacle_action[opened] == -1
    assert d.kind(closed) == "door"


def test_moves_into_walls_or_off_the_grid_are_no_ops(tiny_campus: Campus) -> None:
    d = build_domain(tiny_campus)
    a = key(d, 0, 0)
    assert row(d, a, NORTH) == {a: 1.0}
    assert row(d, a, WEST) == {a: 1.0}
    assert row(d, key(d, 0, 1), SOUTH) == {key(d, 0, 1): 1.0}  # (1, 1) is X
    assert row(d, a, OPEN) == row(d, a, CROSS) == row(d, a, WAIT) == {a: 1.0}


def test_cross_moves_past_the_crosswalk(tiny_campus: Campus) -> None:
    d = build_domain(tiny_campus)
    entry = {key(d, 1, 0, SOUTH, t): p for t, p in zip(("empty", "light", "busy"), (0.5, 0.3, 0.2), strict=True)}
    assert row(d, key(d, 0, 0), SOUTH) == pytest.approx(entry)
    for traffic in ("empty", "light", "busy"):
        s = key(d, 1, 0, SOUTH, traffic)
        assert row(d, s, SOUTH) == {s: 1.0}  # the crosswalk blocks its heading
        assert row(d, s, CROSS) == {key(d, 2, 0): 1.0}  # office c
        assert row(d, s, NORTH) == {key(d, 0, 0): 1.0}  # back to office a
        assert d.obstacle_action[s] == CROSS


def test_wait_changes_traffic_with_the_campus_matrix(tiny_campus: Campus) -> None:
    d = build_domain(tiny_campus)
    values = ("empty", "light", "busy")
    matrix = tiny_campus.traffic_matrix
    for i, traffic in enumerate(values):
        expected = {key(d, 1, 4, NORTH, t): float(matrix[i, j]) for j, t in enumerate(values) if matrix[i, j] > 0}
        assert row(d, key(d, 1, 4, NORTH, traffic), WAIT) == pytest.approx(expected)
    closed = key(d, 2, 2, WEST, "closed")
    assert row(d, closed, WAIT) == {closed: 1.0}  # waiting at a door changes nothing


def test_tau_is_the_most_likely_outcome(tiny_campus: Campus, reference_campus: Campus) -> None:
    d = build_domain(tiny_campus)
    # Entering a crosswalk: entry (.5, .3, .2), so the human takes the robot to "empty".
    assert row(d, key(d, 0, 0), SOUTH, human=True) == {key(d, 1, 0, SOUTH, "empty"): 1.0}
    # Waiting: light -> (.25, .5, .25) keeps light; busy -> (0, .25, .75) keeps busy.
    assert row(d, key(d, 1, 0, SOUTH, "light"), WAIT, human=True) == {key(d, 1, 0, SOUTH, "light"): 1.0}
    assert row(d, key(d, 1, 0, SOUTH, "busy"), WAIT, human=True) == {key(d, 1, 0, SOUTH, "busy"): 1.0}
    # Deterministic rows are unchanged.
    closed = key(d, 0, 2, EAST, "closed")
    assert row(d, closed, OPEN, human=True) == row(d, closed, OPEN)
    # Ties share: on the reference campus the entry traffic is uniform, so tau = T on entering.
    ref = build_domain(reference_campus)
    entering = [s for s in range(ref.n_states) if len(row(ref, s, SOUTH)) == 3]
    assert entering
    for s in entering:
        assert row(ref, s, SOUTH, human=True) == pytest.approx(row(ref, s, SOUTH))
    # In general: tau is supported on the argmax of each row of T and sums to 1.
    t, tau = ref.transitions.toarray(), ref.human_transitions.toarray()
    on_max = t >= t.max(axis=1, keepdims=True) - 1e-12
    assert ((tau > 0) <= on_max).all()
    np.testing.assert_allclose(tau.sum(axis=1), 1.0)


def test_most_likely_outcome_by_hand() -> None:
    t = sp.csr_matrix(np.array([[0.2, 0.5, 0.3], [0.4, 0.4, 0.2], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(most_likely_outcome(t).toarray(), [[0, 1, 0], [0.5, 0.5, 0], [0, 0, 1]])


def test_features_sensed_per_state(tiny_campus: Campus) -> None:
    d = build_domain(tiny_campus)
    full = build_domain(tiny_campus, complete_features(tiny_campus))
    assert d.features(key(d, 0, 0)) == {}
    assert d.features(key(d, 2, 2, WEST, "closed")) == {"region": "b2", "state": "closed"}
    assert d.features(key(d, 1, 4, NORTH, "busy")) == {"region": "r1", "traffic": "busy"}
    s = full.index[(("evening",), 2, 2, WEST, "closed")]
    assert full.features(s) == {
        "region": "b2",
        "size": "large",
        "mechanism": "pull",
        "state": "closed",
        "time_of_day": "evening",
    }


@pytest.mark.parametrize("campus_name", ["tiny", "reference"])
def test_active_global_features_multiply_the_states(
    campus_name: str, tiny_campus: Campus, reference_campus: Campus
) -> None:
    campus = tiny_campus if campus_name == "tiny" else reference_campus
    base = build_domain(campus)
    n_times = len(campus.global_features["time_of_day"])
    active = {**campus.active, "global": ("time_of_day",)}
    timed = build_domain(campus, active)
    assert timed.n_states == n_times * base.n_states
    assert len(timed.obstacle_states) == n_times * len(base.obstacle_states)
    assert len(timed.contexts) == n_times
    # The context never changes within an episode: T is block diagonal over contexts.
    coo = timed.transitions.tocoo()
    ctx = np.array([timed.states[s][0] for s in range(timed.n_states)], dtype=object)
    assert (ctx[coo.row // N_ACTIONS] == ctx[coo.col]).all()
    # Each block is the context-free model.
    block = timed.transitions[: base.n_states * N_ACTIONS, : base.n_states]
    assert (block != base.transitions).nnz == 0
    # Fixed obstacle features do not add states.
    assert build_domain(campus, complete_features(campus)).n_states == timed.n_states


def test_project_maps_complete_states_onto_the_robot_model(tiny_campus: Campus) -> None:
    robot = build_domain(tiny_campus)
    full = build_domain(tiny_campus, complete_features(tiny_campus))
    projection = robot.project(full)
    assert projection.shape == (full.n_states,)
    for i, (_, r, c, heading, dyn) in enumerate(full.states):
        assert robot.states[projection[i]] == ((), r, c, heading, dyn)
        common = robot.features(int(projection[i]))
        assert {f: full.features(i)[f] for f in common} == common
    assert (np.bincount(projection, minlength=robot.n_states) == 2).all()  # morning and evening
    np.testing.assert_array_equal(full.project(full), np.arange(full.n_states))
    np.testing.assert_array_equal(robot.project(robot), np.arange(robot.n_states))


def test_goal_states_and_state_at(tiny_campus: Campus) -> None:
    full = build_domain(tiny_campus, complete_features(tiny_campus))
    goals = full.goal_states(*tiny_campus.offices["d"])
    assert [full.states[g] for g in goals] == [(("morning",), 2, 4, -1, ""), (("evening",), 2, 4, -1, "")]
    s = full.state_at(1, 4, SOUTH, "light", {"time_of_day": "evening"})
    assert full.states[s] == (("evening",), 1, 4, SOUTH, "light")
    assert full.states[full.state_at(0, 1, EAST, "", {"time_of_day": "morning"})] == (("morning",), 0, 1, -1, "")


def test_invalid_feature_sets(tiny_campus: Campus) -> None:
    with pytest.raises(ConfigError, match="unknown feature 'colour'"):
        build_domain(tiny_campus, {"door": ("state", "colour"), "crosswalk": ("traffic",)})
    with pytest.raises(ConfigError, match="dynamic feature 'traffic' must stay active"):
        build_domain(tiny_campus, {"door": ("state",), "crosswalk": ("region",)})
