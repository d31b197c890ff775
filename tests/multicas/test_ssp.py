"""Tests of multicas.ssp: the sparse SSP container and its validation (ModelError cases)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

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
