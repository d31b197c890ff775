"""Tests of multicas.planning: exact values on a hand-checked SSP, residual properties, errors, warm start."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_solver import reference_solve

from multicas.autonomy import initial_allowed_levels, level_mask
from multicas.campus import Campus
from multicas.cas import build_cas
from multicas.domain import build_domain
from multicas.errors import ModelError, PlanningError
from multicas.feedback import feedback_array
from multicas.planning import SWEEP_METHODS, solve
from multicas.ssp import SSP


@st.composite
def proper_ssps(draw: st.DrawFn) -> SSP:
    """Random small SSPs with goal 0 in which action 0 always moves down with positive probability.

    From every state i > 0, action 0 puts mass on some state < i, so "always action 0" reaches the goal
    with probability 1 from everywhere (a proper policy exists); the other actions are arbitrary
    distributions and may be disallowed.
    """
    n_s = draw(st.integers(2, 6))
    n_a = draw(st.integers(1, 3))
    t = np.zeros((n_s, n_a, n_s))
    for s in range(n_s):
        for a in range(n_a):
            support = draw(st.lists(st.integers(0, n_s - 1), min_size=1, max_size=n_s, unique=True))
            if a == 0 and s > 0 and min(support) >= s:
                support.append(draw(st.integers(0, s - 1)))
            weights = draw(st.lists(st.floats(0.05, 1.0), min_size=len(support), max_size=len(support)))
            t[s, a, support] = np.array(weights) / np.sum(weights)
    t[0] = 0.0
    t[0, :, 0] = 1.0  # the goal is absorbing
    costs = np.array(draw(st.lists(st.floats(0.1, 10.0), min_size=n_s * n_a, max_size=n_s * n_a))).reshape(n_s, n_a)
    allowed = np.array(draw(st.lists(st.booleans(), min_size=n_s * n_a, max_size=n_s * n_a))).reshape(n_s, n_a)
    allowed[:, 0] = True
    start = draw(st.integers(0, n_s - 1))
    return SSP(
        transitions=sp.csr_matrix(t.reshape(n_s * n_a, n_s)),
        costs=costs,
        goals=np.array([0]),
        start=start,
        allowed=allowed,
    )


def branch_ssp(risky_cost: float) -> SSP:
    """A 4-state chain with a stochastic branch, two actions per state.

    * state 0 (start): a0 "safe" -> 1 (cost 1); a1 "risky" -> goal 3 w.p. .5, stays in 0 w.p. .5 (cost risky_cost)
    * state 1: a0 -> 2 (cost 1); a1 disallowed (empty row)
    * state 2: a0 -> 3 w.p. .8, back to 1 w.p. .2 (cost 1); a1 -> 3 (cost 5)
    * state 3: goal, both actions self-loops of cost 0

    By hand: V(2) = 1 + .2 V(1) and V(1) = 1 + V(2), so V(2) = 1.2 / .8 = 1.5 and V(1) = 2.5
    (Q(2, a1) = 5 > 1.5). Q(0, safe) = 1 + 2.5 = 3.5; Q(0, risky) = c + .5 V(0) closed form c / .5 = 2c.
    """
    t = np.zeros((4, 2, 4))
    t[0, 0, 1] = 1.0
    t[0, 1, [0, 3]] = 0.5
    t[1, 0, 2] = 1.0
    t[2, 0, [3, 1]] = [0.8, 0.2]
    t[2, 1, 3] = 1.0
    t[3, :, 3] = 1.0
    costs = np.array([[1.0, risky_cost], [1.0, 1.0], [1.0, 5.0], [0.0, 0.0]])
    allowed = np.ones((4, 2), dtype=bool)
    allowed[1, 1] = False
    return SSP(sp.csr_matrix(t.reshape(8, 4)), costs, goals=np.array([3]), start=0, allowed=allowed)


def dense_bellman(ssp: SSP, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One plain synchronous Bellman backup on the dense model (no self-loop trick); returns (V', Q)."""
    t = ssp.transitions.toarray().reshape(ssp.n_states, ssp.n_actions, ssp.n_states)
    q = ssp.costs + t @ values
    q = np.where(ssp.allowed, q, np.inf)
    new = q.min(axis=1)
    new[ssp.goals] = 0.0
    return new, q


@pytest.mark.parametrize(
    ("risky_cost", "v0", "action0"),
    [(1.5, 3.0, 1), (2.0, 3.5, 0), (1.75, 3.5, 0)],  # 2 * 1.75 = 3.5 ties: lowest index wins
)
def test_exact_values_on_hand_checked_chain(risky_cost: float, v0: float, action0: int) -> None:
    ssp = branch_ssp(risky_cost)
    ssp.validate()
    sol = solve(ssp)
    np.testing.assert_allclose(sol.values, [v0, 2.5, 1.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(sol.q_values[0], [3.5, 2 * risky_cost], atol=1e-9)
    np.testing.assert_allclose(sol.q_values[2], [1.5, 5.0], atol=1e-9)
    assert sol.q_values[1, 1] == np.inf  # disallowed
    assert sol.policy[:3].tolist() == [action0, 0, 0]
    assert sol.residual <= 1e-10


def test_closed_form_self_loop_converges_in_few_sweeps() -> None:
    # Without the closed form, the risky self-loop alone would need ~log2(1/1e-10) = 34 sweeps.
    sol = solve(branch_ssp(1.5))
    assert sol.iterations < 34


@pytest.mark.parametrize("method", SWEEP_METHODS)
def test_planning_error_when_max_iterations_is_too_small(method: str) -> None:
    with pytest.raises(PlanningError, match=r"did not converge in 1 sweeps \(residual"):
        solve(branch_ssp(2.0), max_iterations=1, method=method)


def test_dead_end_states_get_infinite_value() -> None:
    # 0 -> goal 1 or dead end 2 with .5 each; 3 -> goal surely. V(0) = V(2) = inf, V(3) = 1.
    t = np.zeros((4, 4))
    t[0, [1, 2]] = 0.5
    t[1, 1] = t[2, 2] = 1.0
    t[3, 1] = 1.0
    ssp = SSP(sp.csr_matrix(t), np.ones((4, 1)), goals=np.array([1]), start=3)
    ssp.validate()
    sol = solve(ssp)
    assert sol.values.tolist() == [np.inf, 0.0, np.inf, 1.0]


def test_warm_start_from_the_solution_takes_one_sweep() -> None:
    ssp = branch_ssp(1.5)
    cold = solve(ssp)
    warm = solve(ssp, warm_start=cold.values)
    assert warm.iterations == 1
    np.testing.assert_allclose(warm.values, cold.values, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(proper_ssps(), st.data())
def test_generated_rows_sum_to_one_and_a_broken_row_is_rejected(ssp: SSP, data: st.DataObject) -> None:
    sums = np.asarray(ssp.transitions.sum(axis=1)).ravel()
    np.testing.assert_allclose(sums, 1.0, atol=1e-12)
    ssp.validate()
    assert ssp.can_reach_goal().all()
    # Scale one allowed row so it no longer sums to 1.
    rows = np.flatnonzero(ssp.allowed.ravel())
    row = data.draw(st.sampled_from(rows.tolist()))
    factor = data.draw(st.sampled_from([0.5, 0.99, 1.01, 2.0]))
    dense = ssp.transitions.toarray()
    dense[row] *= factor
    broken = SSP(dense, ssp.costs, ssp.goals, ssp.start, allowed=ssp.allowed)
    with pytest.raises(ModelError, match="sums to"):
        broken.validate()


@settings(max_examples=50, deadline=None)
@given(proper_ssps())
def test_solution_is_a_fixed_point_of_the_plain_bellman_backup(ssp: SSP) -> None:
    ssp.validate()
    sol = solve(ssp)
    assert np.isfinite(sol.values).all()
    new, q = dense_bellman(ssp, sol.values)
    assert np.max(np.abs(new - sol.values)) < 1e-8
    # The greedy policy is allowed, attains the minimum, and its exact value (linear solve) is V.
    n = ssp.n_states
    assert ssp.allowed[np.arange(n), sol.policy].all()
    np.testing.assert_allclose(q[np.arange(n), sol.policy][1:], sol.values[1:], rtol=1e-8, atol=1e-8)
    t = ssp.transitions.toarray().reshape(n, ssp.n_actions, n)
    p_pi = t[np.arange(n), sol.policy][1:, 1:]  # state 0 is the goal
    c_pi = ssp.costs[np.arange(n), sol.policy][1:]
    exact = np.linalg.solve(np.eye(n - 1) - p_pi, c_pi)
    np.testing.assert_allclose(sol.values[1:], exact, rtol=1e-7, atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(proper_ssps())
def test_warm_start_from_any_values_reaches_the_same_fixed_point(ssp: SSP) -> None:
    cold = solve(ssp)
    rng = np.random.default_rng(ssp.n_states * 7 + ssp.n_actions)
    warm = solve(ssp, warm_start=rng.uniform(0.0, 50.0, ssp.n_states))
    np.testing.assert_allclose(warm.values, cold.values, rtol=1e-8, atol=1e-8)


def test_warm_start_after_a_feedback_change_on_reference(reference_campus: Campus) -> None:
    """Replanning after a few feedback values change: the same values as a cold start, fewer sweeps."""
    domain = build_domain(reference_campus)
    rng = np.random.default_rng(3)
    feedback = feedback_array(domain, {})
    obstacles = domain.obstacle_states
    feedback[obstacles, domain.obstacle_action[obstacles]] = rng.uniform(0.05, 1.0, (len(obstacles), 2))
    allowed = level_mask(initial_allowed_levels(domain.flagged))
    goals = domain.goal_states(*reference_campus.offices["t"])
    start = domain.cell_state(*reference_campus.offices["b"])
    first = solve(build_cas(domain, feedback, allowed, goals, start))
    changed = rng.choice(obstacles, 5, replace=False)
    feedback[changed, domain.obstacle_action[changed]] = rng.uniform(0.05, 1.0, (5, 2))
    ssp = build_cas(domain, feedback, allowed, goals, start)
    ssp.validate()
    cold = solve(ssp)
    warm = solve(ssp, warm_start=first.values)
    np.testing.assert_allclose(warm.values, cold.values, rtol=0, atol=1e-9)
    assert warm.iterations < cold.iterations
    assert (warm.policy == cold.policy).all()


def with_dead_ends(ssp: SSP, n_dead: int) -> SSP:
    """``ssp`` plus ``n_dead`` states that only lead to each other (never to the goal)."""
    n_s, n_a = ssp.n_states, ssp.n_actions
    t = ssp.transitions.toarray().reshape(n_s, n_a, n_s)
    big = np.zeros((n_s + n_dead, n_a, n_s + n_dead))
    big[:n_s, :, :n_s] = t
    for k in range(n_dead):
        big[n_s + k, :, n_s + (k + 1) % n_dead] = 1.0
    if n_s > 1:  # the last live state's last action now risks a dead end
        big[n_s - 1, n_a - 1] *= 0.5
        big[n_s - 1, n_a - 1, n_s] += 0.5
    costs = np.vstack([ssp.costs, np.ones((n_dead, n_a))])
    allowed = np.vstack([ssp.allowed, np.ones((n_dead, n_a), dtype=bool)])
    return SSP(sp.csr_matrix(big.reshape(-1, n_s + n_dead)), costs, ssp.goals, ssp.start, allowed)


@settings(max_examples=80, deadline=None)
@given(proper_ssps(), st.integers(0, 2), st.integers(0, 2**32 - 1))
def test_solver_equals_the_full_sweep_reference_bit_for_bit(ssp: SSP, n_dead: int, seed: int) -> None:
    """Synchronous sweeps on the grid (``jacobi``) change nothing against sweeping every row: values, Q,
    policy, sweeps and residual are equal; the default solver reaches the same fixed point."""
    if n_dead:
        ssp = with_dead_ends(ssp, n_dead)
    rng = np.random.default_rng(seed)
    for warm in (None, rng.uniform(0.0, 30.0, ssp.n_states)):
        sol = solve(ssp, warm_start=warm, method="jacobi")
        values, q, policy, sweeps, residual = reference_solve(ssp, warm)
        np.testing.assert_array_equal(sol.values, values)
        np.testing.assert_array_equal(sol.q_values, q)
        np.testing.assert_array_equal(sol.policy, policy)
        assert (sol.iterations, sol.residual) == (sweeps, residual)
        fast = solve(ssp, warm_start=warm)
        np.testing.assert_array_equal(np.isfinite(fast.values), np.isfinite(values))
        np.testing.assert_allclose(fast.values, values, rtol=0, atol=1e-8)
        np.testing.assert_allclose(fast.q_values, q, rtol=0, atol=1e-8)
        assert np.all(q[np.arange(ssp.n_states), fast.policy] <= q.min(axis=1) + 1e-8)
        assert fast.iterations <= sweeps
    if sweeps > 1:  # the same sweep count decides when PlanningError is raised
        with pytest.raises(PlanningError):
            solve(ssp, warm_start=warm, max_iterations=sweeps - 1, method="jacobi")
        with pytest.raises(PlanningError):
            reference_solve(ssp, warm, max_iterations=sweeps - 1)


def test_an_unknown_sweep_method_is_refused() -> None:
    with pytest.raises(PlanningError, match="unknown sweep method 'newton'"):
        solve(branch_ssp(1.5), method="newton")


def test_policy_evaluation_solves_a_loop_between_states_in_one_sweep() -> None:
    """A retry loop through another state (2 -> 1 -> 2 with probability .2) is a geometric tail for plain
    sweeps, about 15 of them to 1e-10 here; the exact evaluation of the loop ends it after one sweep."""
    ssp = branch_ssp(2.0)  # safe is optimal at state 0: the first policy (risky, nearest the goal) is not
    jacobi = solve(ssp, method="jacobi")
    fast = solve(ssp)
    assert jacobi.iterations >= 10
    assert fast.iterations == 2  # one sweep that finds the better action, one that confirms it
    np.testing.assert_allclose(fast.values, [3.5, 2.5, 1.5, 0.0], rtol=0, atol=1e-12)


def test_states_that_risk_a_dead_end_under_every_policy_are_infinite_from_any_start() -> None:
    """0 -> {goal 1, dead 2} is infinite although the goal is reachable from it; 3 -> {0, goal 1}: also
    infinite; 4 -> 5 and 5 -> {4, goal}: finite through a loop, V(5) = 1 + V(4) / 2 = 3, V(4) = 4."""
    t = np.zeros((6, 6))
    t[0, [1, 2]] = 0.5
    t[1, 1] = t[2, 2] = 1.0
    t[3, [0, 1]] = 0.5
    t[4, 5] = 1.0
    t[5, [4, 1]] = [0.5, 0.5]
    ssp = SSP(sp.csr_matrix(t), np.ones((6, 1)), goals=np.array([1]), start=5)
    for warm in (None, np.zeros(6), np.full(6, 7.0)):
        sol = solve(ssp, warm_start=warm)
        assert sol.values.tolist() == [np.inf, 0.0, np.inf, np.inf, 4.0, 3.0]


@pytest.mark.parametrize("n", [30, 300])
def test_a_random_walk_larger_than_an_exact_component_reaches_the_same_fixed_point(n: int) -> None:
    """A walk on a line that steps towards the goal w.p. .6 and back w.p. .4 is one strongly connected
    component of n states: beyond MAX_EXACT_COMPONENT it is left to the sweeps, below it solved exactly."""
    t = np.zeros((n, 2, n))
    for s in range(1, n):
        t[s, 0, s - 1] = 0.6
        t[s, 0, min(s + 1, n - 1)] += 0.4
        t[s, 1, s - 1] = 1.0  # a sure step that costs more
    t[0, :, 0] = 1.0
    costs = np.column_stack([np.ones(n), np.full(n, 5.5)])  # the walk (5 per step on average) is optimal
    costs[0] = 0.0
    ssp = SSP(sp.csr_matrix(t.reshape(2 * n, n)), costs, goals=np.array([0]), start=n - 1)
    ssp.validate()
    reference = solve(ssp, method="jacobi")
    fast = solve(ssp)
    np.testing.assert_allclose(fast.values, reference.values, rtol=0, atol=1e-8)
    np.testing.assert_array_equal(fast.policy, reference.policy)
    assert fast.iterations < reference.iterations


def test_warm_up_compiles_every_version_a_campus_plan_uses(reference_campus: Campus) -> None:
    """After warm_up, planning a campus CAS, its kappa update's Q, the Q of its obstacle pairs (the plan an
    agent reports) and the truth-side policy value compile or load nothing new: an agent process that warms
    up never compiles behind the world's step deadline, nor loads a kernel in its first episode."""
    from multicas import _components, _sweeps
    from multicas.cas import all_level_q, pair_q, plan
    from multicas.planning import warm_up
    from multicas.ssp import policy_values

    warm_up()
    kernels = [_sweeps.build_grid, _sweeps.sweep_setup, _sweeps.sweep, _sweeps.q_table, _sweeps.row_q]
    kernels += [_sweeps.row_parts, _components.evaluate, _components.policy_evaluation]
    before = [len(k.signatures) for k in kernels]
    assert min(before) >= 1
    domain = build_domain(reference_campus)
    allowed = level_mask(initial_allowed_levels(domain.flagged))
    goals = domain.goal_states(*reference_campus.offices["t"])
    model = build_cas(
        domain, feedback_array(domain, {}), allowed, goals, domain.cell_state(*reference_campus.offices["b"])
    )
    result = plan(model)
    plan(model, warm_start=result.values)
    all_level_q(model, result.values, only=domain.flagged)
    obstacles = np.flatnonzero(domain.obstacle_action >= 0)
    pair_q(domain, feedback_array(domain, {}), result.values, obstacles, domain.obstacle_action[obstacles])
    policy_values(model, result.solution.policy, only_from=np.array([model.start]))
    assert [len(k.signatures) for k in kernels] == before
