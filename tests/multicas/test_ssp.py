"""Tests of multicas.ssp: the sparse SSP container and its validation (ModelError cases)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from multicas.errors import ModelError
from multicas.ssp import SSP, policy_values


def chain_ssp() -> SSP:
    """0 -> 1 -> 2 (goal), one action, deterministic."""
    t = np.zeros((3, 3))
    t[0, 1] = t[1, 2] = t[2, 2] = 1.0
    return SSP(transitions=sp.csr_matrix(t), costs=np.ones((3, 1)), goals=np.array([2]), start=0)


def test_doctest_example_validates_and_reports_shape() -> None:
    ssp = chain_ssp()
    ssp.validate()
    assert (ssp.n_states, ssp.n_actions) == (3, 1)
    assert ssp.allowed is not None
    assert ssp.allowed.all()  # all actions allowed by default


def test_row_not_summing_to_one_names_state_and_action() -> None:
    t = np.zeros((3 * 2, 3))
    t[[0, 2, 4, 5], [1, 2, 2, 2]] = 1.0
    t[1, 0] = 0.7  # state 0, action 1 sums to 0.7
    ssp = SSP(transitions=t, costs=np.ones((3, 2)), goals=np.array([2]), start=0)
    with pytest.raises(ModelError, match=r"state 0, action 1 sums to 0\.7"):
        ssp.validate()


def test_disallowed_rows_may_be_empty() -> None:
    t = np.zeros((3 * 2, 3))
    t[[0, 2, 4, 5], [1, 2, 2, 2]] = 1.0  # action 1 of states 0 and 1 have empty rows
    allowed = np.array([[True, False], [True, False], [True, True]])
    SSP(transitions=t, costs=np.ones((3, 2)), goals=np.array([2]), start=0, allowed=allowed).validate()


def test_goal_unreachable_from_start() -> None:
    # 0 <-> 1, and 2 is a goal nobody can reach.
    t = np.zeros((3, 3))
    t[0, 1] = t[1, 0] = t[2, 2] = 1.0
    ssp = SSP(transitions=t, costs=np.ones((3, 1)), goals=np.array([2]), start=0)
    with pytest.raises(ModelError, match="no goal state is reachable from the start state 0"):
        ssp.validate()
    np.testing.assert_array_equal(ssp.can_reach_goal(), [False, False, True])


def test_goal_reachable_only_through_a_disallowed_action() -> None:
    t = np.zeros((2 * 2, 2))
    t[0, 0] = 1.0  # state 0, action 0: stay
    t[1, 1] = 1.0  # state 0, action 1: to the goal, but disallowed
    t[2, 1] = t[3, 1] = 1.0
    allowed = np.array([[True, False], [True, True]])
    ssp = SSP(transitions=t, costs=np.ones((2, 2)), goals=np.array([1]), start=0, allowed=allowed)
    with pytest.raises(ModelError, match="reachable"):
        ssp.validate()


def test_state_without_allowed_action() -> None:
    ssp = chain_ssp()
    ssp.allowed[1, 0] = False
    with pytest.raises(ModelError, match="state 1 has no allowed action"):
        ssp.validate()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("shape", "transitions have shape"),
        ("negative_cost", "non-negative"),
        ("nan_cost", "finite"),
        ("negative_probability", "negative transition probability"),
        ("start", "out of range"),
        ("goal", "out of range"),
    ],
)
def test_other_malformed_models(change: str, message: str) -> None:
    ssp = chain_ssp()
    t, costs, goals, start = ssp.transitions.toarray(), ssp.costs.copy(), ssp.goals, ssp.start
    if change == "shape":
        t = t[:2]
    elif change == "negative_cost":
        costs[0, 0] = -1.0
    elif change == "nan_cost":
        costs[0, 0] = np.nan
    elif change == "negative_probability":
        t[0, :] = [0.0, 1.5, -0.5]
    elif change == "start":
        start = 3
    else:
        goals = np.array([5])
    with pytest.raises(ModelError, match=message):
        SSP(transitions=t, costs=costs, goals=goals, start=start).validate()


def test_allowed_mask_of_wrong_shape() -> None:
    ssp = chain_ssp()
    ssp.allowed = np.ones((3, 2), dtype=bool)
    with pytest.raises(ModelError, match="allowed mask"):
        ssp.validate()


def test_policy_values_solve_the_linear_system_and_mark_what_never_arrives() -> None:
    # 0 -> 1 with probability 1/2 (else stay) under action 0; action 1 stays in 0 for ever; 1 -> 2 (goal).
    transitions = sp.csr_matrix(np.array([[0.5, 0.5, 0], [1, 0, 0], [0, 0, 1], [0, 1, 0], [0, 0, 1], [0, 0, 1]]))
    ssp = SSP(transitions=transitions, costs=np.ones((3, 2)), goals=np.array([2]), start=0)
    np.testing.assert_allclose(policy_values(ssp, np.array([0, 0, 0])), [3.0, 1.0, 0.0])
    np.testing.assert_array_equal(policy_values(ssp, np.array([1, 0, 0])), [np.inf, 1.0, 0.0])
    np.testing.assert_allclose(policy_values(ssp, np.array([0, 0, 0]), np.array([1.0, 2.0, 5.0])), [7.0, 3.0, 0.0])
    with pytest.raises(ModelError, match="one action"):
        policy_values(ssp, np.array([0, 2, 0]))


def test_policy_values_from_some_states_match_the_full_solve_on_what_they_reach() -> None:
    from multicas.autonomy import initial_allowed_levels, level_mask
    from multicas.campus import load_campus
    from multicas.cas import build_cas, plan
    from multicas.domain import build_domain
    from multicas.feedback import feedback_array

    domain = build_domain(load_campus("large"))
    goals = domain.goal_states(*load_campus("large").offices["a"])
    model = build_cas(
        domain, feedback_array(domain, {}), level_mask(initial_allowed_levels(domain.flagged)), goals, int(goals[0])
    )
    policy = plan(model).solution.policy
    full = policy_values(model, policy)
    for start in (0, 100, domain.n_states - 1):
        some = policy_values(model, policy, only_from=np.array([start]))
        reached = ~np.isnan(some)
        assert reached[start]
        assert reached.sum() < domain.n_states
        np.testing.assert_allclose(some[reached], full[reached], rtol=1e-10)


def dense_policy_values(t: np.ndarray, costs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The reference: V of the policy with transitions ``t`` (n x n) by one dense solve, inf where the
    policy may reach a state from which it never arrives."""
    n = len(costs)
    p = np.where(goal[:, None], 0.0, t)
    edges = p > 0
    reach = edges | np.eye(n, dtype=bool)
    for _ in range(int(np.ceil(np.log2(n))) + 1):  # transitive closure by squaring
        reach = reach | ((reach.astype(int) @ reach.astype(int)) > 0)
    arrives = reach[:, goal].any(axis=1)
    stuck = reach[:, ~arrives].any(axis=1)
    values = np.full(n, np.inf)
    values[goal] = 0.0
    live = ~goal & ~stuck
    if live.any():
        sub = p[np.ix_(live, live)]
        values[live] = np.linalg.solve(np.eye(live.sum()) - sub, costs[live])
    return values


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 9), st.integers(0, 2**32 - 1), st.floats(0.0, 0.9))
def test_policy_values_equal_a_dense_solve_with_loops_and_dead_ends(n: int, seed: int, closed: float) -> None:
    """Random policies on random SSPs: self-loops, loops through several states, states that never arrive."""
    rng = np.random.default_rng(seed)
    t = np.zeros((n, n))
    for s in range(n):
        support = rng.choice(n, size=int(rng.integers(1, min(n, 3) + 1)), replace=False)
        t[s, support] = rng.uniform(0.1, 1.0, support.size)
        t[s] /= t[s].sum()
    goal = np.zeros(n, dtype=bool)
    goal[0] = True
    t[0] = 0.0
    t[0, 0] = 1.0
    if rng.random() < closed:  # a state that only loops on itself: it and whatever may reach it never arrive
        trap = int(rng.integers(1, n))
        t[trap] = 0.0
        t[trap, trap] = 1.0
    costs = rng.uniform(0.5, 3.0, n)
    ssp = SSP(sp.csr_matrix(t), costs[:, None], goals=np.array([0]), start=n - 1)
    expected = dense_policy_values(t, costs, goal)
    got = policy_values(ssp, np.zeros(n, dtype=np.int64))
    np.testing.assert_array_equal(np.isinf(got), np.isinf(expected))
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
    start = int(rng.integers(0, n))
    some = policy_values(ssp, np.zeros(n, dtype=np.int64), only_from=np.array([start]))
    reached = ~np.isnan(some)
    assert reached[start]
    np.testing.assert_allclose(some[reached], expected[reached], rtol=1e-9, atol=1e-9)


def test_policy_values_of_a_loop_too_large_for_one_exact_block_fall_back_to_a_sparse_solve() -> None:
    """A 400-state walk (.6 towards the goal, .4 back) is one component beyond the compiled solver's size."""
    n = 400
    t = np.zeros((n, n))
    for s in range(1, n):
        t[s, s - 1] = 0.6
        t[s, min(s + 1, n - 1)] += 0.4
    t[0, 0] = 1.0
    costs = np.ones(n)
    costs[0] = 0.0
    ssp = SSP(sp.csr_matrix(t), costs[:, None], goals=np.array([0]), start=n - 1)
    goal = np.zeros(n, dtype=bool)
    goal[0] = True
    np.testing.assert_allclose(
        policy_values(ssp, np.zeros(n, dtype=np.int64)), dense_policy_values(t, costs, goal), rtol=1e-9
    )
