"""Tests of multicas.cas: hand-computed CAS values, Eq. (1) term by term, allowed levels, the built model."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_solver import (
    assert_equivalent_plan,
    assert_same_plan,
    reference_build,
    reference_level_q,
    reference_solve,
)

from multicas import cas as cas_module
from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus, load_campus
from multicas.cas import N_CAS_ACTIONS, CASModel, all_level_q, build_cas, no_feedback, plan
from multicas.domain import DomainModel, build_domain
from multicas.planning import Solution, solve
from multicas.ssp import SSP
from multicas.types import ACTION_INDEX, CROSS, N_ACTIONS, N_LEVELS, OPEN, WAIT

EAST, WEST = ACTION_INDEX["east"], ACTION_INDEX["west"]


def solve_line(domain: DomainModel, feedback: np.ndarray, kappa: int) -> tuple[np.ndarray, object]:
    """Plan a -> b with kappa(s, obstacle action) = ``kappa``; returns (allowed levels, plan)."""
    levels = initial_allowed_levels(domain.flagged)
    levels[domain.flagged] = kappa
    goals = domain.goal_states(0, 2)
    ssp = build_cas(domain, feedback, level_mask(levels), goals, domain.cell_state(0, 0))
    ssp.validate()
    return levels, plan(ssp)


@pytest.mark.parametrize(
    ("kappa", "approve", "no_override", "v_door", "level"),
    [
        # kappa {0,1}: level 0 costs 1 + 10 = 11; level 1 costs 3 per ask, succeeds w.p. p: 3 / p.
        (1, 0.5, 0.5, 1 + 6.0, 1),  # min(11, 6) + V(open door) = 1
        (1, 0.25, 0.5, 1 + 11.0, 0),  # 3 / .25 = 12 > 11
        # kappa {0,1,2}: level 2 costs 1 + 1 + 10 x P(override) and always ends at the open door.
        (2, 0.9, 0.9, 1 + 3.0, 2),  # level 1: 3 / .9 = 3.33 > 3
        (2, 0.9, 0.5, 1 + 3 / 0.9, 1),  # level 2: 2 + 5 = 7
        # kappa all: level 3 costs 1 and always wins in the model (hence the gate on level 3).
        (3, 0.1, 0.1, 1 + 1.0, 3),
    ],
)
def test_hand_computed_door_cas(
    line_campus: Callable[[str], Campus], kappa: int, approve: float, no_override: float, v_door: float, level: int
) -> None:
    domain = build_domain(line_campus("D"))
    assert domain.n_states == 2 + 8
    closed = domain.index[((), 0, 1, EAST, "closed")]
    feedback = no_feedback(domain.n_states)
    feedback[domain.flagged] = (approve, no_override)
    _, result = solve_line(domain, feedback, kappa)
    a = domain.cell_state(0, 0)
    # Moves are deterministic and unflagged: level 3 at cost 1 each. V(a) = 1 + V(closed door, heading east).
    assert result.values[closed] == pytest.approx(v_door, abs=1e-9)
    assert result.values[a] == pytest.approx(1 + v_door, abs=1e-9)
    assert (int(result.action[a]), int(result.level[a])) == (EAST, 3)
    assert (int(result.action[closed]), int(result.level[closed])) == (OPEN, level)
    expected_q = [11.0 + 1, 3 / approve + 1, 2 + 10 * (1 - no_override) + 1, 1.0 + 1]
    q = result.q[closed, OPEN]
    np.testing.assert_allclose(q[: kappa + 1], expected_q[: kappa + 1], atol=1e-9)
    assert np.isinf(q[kappa + 1 :]).all()


def test_hand_computed_crosswalk_cas(line_campus: Callable[[str], Campus]) -> None:
    """a C b with uniform entry traffic; P(approve) empty 1, light .5, busy 0; kappa {0, 1}.

    The robot's model resamples the traffic whenever it enters the crosswalk, so stepping back to a and
    in again ("retreat", 2 moves) is an option next to waiting:
    V_empty = 3 (level 1, always approved).
    V_busy = min(11 (level 0), inf (level 1: never approved), retreat = 2 + (V_e + V_l + V_b) / 3,
    wait = 1 + .25 V_l + .75 V_b). With V_l = 6: retreat gives V_b = 2 + (9 + V_b) / 3, so V_b = 7.5,
    and wait would cost 1 + 1.5 + 5.625 = 8.125.
    V_light = min(11, 3 / .5 = 6, wait = 1 + .75 + 3 + 1.875 = 6.625, retreat = 2 + 16.5 / 3 = 7.5) = 6.
    V(a) = 1 + (3 + 6 + 7.5) / 3 = 6.5.
    """
    domain = build_domain(line_campus("C"))
    assert domain.n_states == 2 + 12
    feedback = no_feedback(domain.n_states)
    for traffic, p in (("empty", 1.0), ("light", 0.5), ("busy", 0.0)):
        s = domain.index[((), 0, 1, EAST, traffic)]
        feedback[s, CROSS] = p
    _, result = solve_line(domain, feedback, 1)
    state = {t: domain.index[((), 0, 1, EAST, t)] for t in ("empty", "light", "busy")}
    assert result.values[state["empty"]] == pytest.approx(3.0, abs=1e-9)
    assert result.values[state["light"]] == pytest.approx(6.0, abs=1e-9)
    assert result.values[state["busy"]] == pytest.approx(7.5, abs=1e-9)
    assert result.values[domain.cell_state(0, 0)] == pytest.approx(6.5, abs=1e-9)
    chosen = {t: (int(result.action[s]), int(result.level[s])) for t, s in state.items()}
    assert chosen == {"empty": (CROSS, 1), "light": (CROSS, 1), "busy": (WEST, 3)}
    # Q solves self-loops in closed form: the cost of repeating (a, l) until it leaves s. For the chosen
    # actions this is V; for others it ranks like the one-step Q (same sign of Q - V) but differs in value:
    # wait at busy: (1 + .25 V_l) / (1 - .75) = 10 (one-step: 8.125); at light: (1 + .75 + 1.875) / .5 = 7.25.
    assert result.q[state["busy"], WAIT, 3] == pytest.approx(10.0, abs=1e-9)
    assert result.q[state["light"], WAIT, 3] == pytest.approx(7.25, abs=1e-9)
    assert result.q[state["busy"], CROSS, 0] == pytest.approx(11.0, abs=1e-9)
    assert result.q[state["busy"], CROSS, 1] == np.inf  # never approved: a pure self-loop


@pytest.mark.parametrize("case", ["tiny", "tiny_timed", "small"])
def test_augmented_transitions_match_eq1_term_by_term(tiny_campus: Campus, case: str) -> None:
    campus = load_campus("small") if case == "small" else tiny_campus
    active = {**campus.active, "global": ("time_of_day",) if case == "tiny_timed" else ()}
    domain = build_domain(campus, active)
    n = domain.n_states
    rng = np.random.default_rng(len(case))
    feedback = rng.uniform(0.0, 1.0, (n, N_ACTIONS, 2))
    feedback[rng.random((n, N_ACTIONS)) < 0.1] = (0.0, 1.0)
    feedback[rng.random((n, N_ACTIONS)) < 0.1] = (1.0, 0.0)
    allowed = rng.random((n, N_ACTIONS, N_LEVELS)) < 0.7
    allowed[..., 0] = True
    costs = CostModel(human_cost=(7.0, 3.0, 1.5, 0.0), override_cost=4.0, autonomy_cost=(0.0, 0.5, 1.0, 2.0))
    offices = sorted(campus.offices)
    goals = domain.goal_states(*campus.offices[offices[-1]])
    start = domain.cell_state(*campus.offices[offices[0]], domain.contexts[0])
    ssp = build_cas(domain, feedback, allowed, goals, start, costs)
    ssp.validate()
    assert ssp.transitions.shape == (n * N_CAS_ACTIONS, n)
    assert ssp.costs.shape == (n, N_CAS_ACTIONS)
    np.testing.assert_array_equal(ssp.allowed, allowed.reshape(n, N_CAS_ACTIONS))
    got = ssp.transitions.toarray().reshape(n, N_ACTIONS, N_LEVELS, n)
    got_cost = ssp.costs.reshape(n, N_ACTIONS, N_LEVELS)
    t = domain.transitions.toarray().reshape(n, N_ACTIONS, n)
    tau = domain.human_transitions.toarray().reshape(n, N_ACTIONS, n)
    stay = np.eye(n)
    assert (tau != t).any()  # tau differs from T somewhere, so levels 0 and 2 are really tested
    for s in range(n):
        approve, no_override = feedback[s, :, 0:1], feedback[s, :, 1:2]  # (N_ACTIONS, 1)
        expected = np.stack(
            [
                tau[s],  # level 0: the human does it
                approve * t[s] + (1 - approve) * stay[s],  # level 1: approve -> T, disapprove -> stay in s
                no_override * t[s] + (1 - no_override) * tau[s],  # level 2: none -> T, override -> tau
                t[s],  # level 3: the robot alone
            ],
            axis=1,
        )
        np.testing.assert_allclose(got[s], expected, rtol=0, atol=1e-12)
        for level in range(N_LEVELS):
            cost = domain.costs[s] + costs.autonomy_cost[level] + costs.human_cost[level]
            if level == 2:
                cost = cost + costs.override_cost * (1 - no_override[:, 0])
            np.testing.assert_allclose(got_cost[s, :, level], cost, rtol=0, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), goal=st.sampled_from("abcd"))
def test_policy_never_picks_a_level_outside_kappa(tiny_campus: Campus, seed: int, goal: str) -> None:
    domain = build_domain(tiny_campus)
    rng = np.random.default_rng(seed)
    kappa = rng.integers(0, N_LEVELS, (domain.n_states, N_ACTIONS)).astype(np.int8)
    feedback = rng.uniform(0.0, 1.0, (domain.n_states, N_ACTIONS, 2))
    goals = domain.goal_states(*tiny_campus.offices[goal])
    start = domain.cell_state(*tiny_campus.offices["a" if goal != "a" else "b"])
    mask = level_mask(kappa)
    ssp = build_cas(domain, feedback, mask, goals, start)
    ssp.validate()
    result = plan(ssp)
    live = np.setdiff1d(np.arange(domain.n_states), goals)
    assert np.isfinite(result.values[live]).all()
    assert (result.level[live] <= kappa[live, result.action[live]]).all()
    assert mask[live, result.action[live], result.level[live]].all()
    np.testing.assert_allclose(result.q[live, result.action[live], result.level[live]], result.values[live])
    # all_level_q agrees with the solver's Q wherever the level is allowed.
    q_all = all_level_q(ssp, result.values)
    np.testing.assert_allclose(q_all[live][mask[live]], result.q[live][mask[live]], rtol=1e-9)
    np.testing.assert_array_equal(q_all, reference_level_q(ssp, result.values))  # the same operations
    # ... and computed for some state-actions only, it gives their very numbers (inf elsewhere).
    q_some = all_level_q(ssp, result.values, only=domain.flagged)
    np.testing.assert_array_equal(q_some[domain.flagged], q_all[domain.flagged])
    assert np.isinf(q_some[~domain.flagged]).all()


def test_the_model_owns_its_matrix_and_plans_generically_once_it_is_replaced(
    reference_campus: Campus, monkeypatch: pytest.MonkeyPatch
) -> None:
    domain = build_domain(reference_campus)
    rng = np.random.default_rng(11)
    feedback = no_feedback(domain.n_states)
    feedback[domain.flagged] = rng.uniform(0.05, 1.0, (int(domain.flagged.sum()), 2))
    allowed = level_mask(initial_allowed_levels(domain.flagged))
    goals = domain.goal_states(*reference_campus.offices["t"])
    start = domain.cell_state(*reference_campus.offices["b"])
    model = build_cas(domain, feedback, allowed, goals, start)
    assert isinstance(model, CASModel)
    assert model.fast is not None
    assert model.has_built_matrix()
    generic: list[SSP] = []

    def spy(ssp: SSP, **kwargs: Any) -> Solution:
        generic.append(ssp)
        return solve(ssp, **kwargs)

    monkeypatch.setattr(cas_module, "solve", spy)
    fast = plan(model)
    assert generic == []
    reference = reference_solve(SSP(*reference_build(domain, feedback), goals, start, model.allowed.copy()))
    assert_equivalent_plan(fast, reference)
    assert_same_plan(plan(model, method="jacobi"), reference)
    # The matrix cannot be edited in place (so the fast path's data cannot silently describe another matrix).
    matrix = model.transitions
    for array in (matrix.data, matrix.indices, matrix.indptr):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = array[0]
    with pytest.raises(ValueError, match="read-only"):
        matrix.data *= 2.0
    with pytest.raises(ValueError, match="read-only"):
        matrix[0, matrix.indices[0]] = 0.5  # an existing entry: scipy writes into the data array
    assert model.has_built_matrix()
    assert_equivalent_plan(plan(model), reference)
    assert generic == []
    # A plain SSP with the same matrix is planned by the generic solver, with the same result.
    plain = SSP(matrix, model.costs, goals, start, model.allowed)
    assert_same_plan(plan(plain, method="jacobi"), reference)
    assert generic == [plain]
    # Replacing one of the matrix's arrays (here by an edited copy of the data) is followed by the generic
    # solver: halving the probabilities of the start's chosen row makes that row, and so the start, cheaper.
    chosen = start * N_CAS_ACTIONS + int(fast.action[start]) * N_LEVELS + int(fast.level[start])
    edited = matrix.data.copy()
    edited[matrix.indptr[chosen] : matrix.indptr[chosen + 1]] *= 0.5
    matrix.data = edited
    assert not model.has_built_matrix()
    replanned = plan(model)
    assert_equivalent_plan(replanned, reference_solve(SSP(matrix.copy(), model.costs, goals, start, model.allowed)))
    assert replanned.values[start] < fast.values[start]
    assert generic == [plain, model]


def test_a_read_only_feedback_array_is_built_once_for_every_model_that_uses_it(reference_campus: Campus) -> None:
    domain = build_domain(reference_campus)
    feedback = no_feedback(domain.n_states)
    feedback[domain.flagged] = 0.7
    goals = domain.goal_states(*reference_campus.offices["a"])
    mask = level_mask(initial_allowed_levels(domain.flagged))
    fresh = [build_cas(domain, feedback, mask, goals, int(goals[0])) for _ in range(2)]
    assert not np.shares_memory(fresh[0].transitions.data, fresh[1].transitions.data)
    feedback.flags.writeable = False
    shared = [build_cas(domain, feedback, mask, goals, int(goals[0])) for _ in range(2)]
    assert np.shares_memory(shared[0].transitions.data, shared[1].transitions.data)
    np.testing.assert_array_equal(shared[0].transitions.toarray(), fresh[0].transitions.toarray())
    np.testing.assert_array_equal(plan(shared[1]).values, plan(fresh[1]).values)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pair_q_is_all_level_q_of_the_built_model_at_those_pairs(reference_campus: Campus, seed: int) -> None:
    """Q of chosen pairs from the domain's rows alone: every level, certain and impossible answers, dead ends."""
    domain = build_domain(reference_campus)
    rng = np.random.default_rng(seed)
    feedback = rng.random((domain.n_states, N_ACTIONS, 2))
    feedback[feedback < 0.15] = 0.0  # never approved / always overridden: rows that drop a branch
    feedback[feedback > 0.85] = 1.0
    goals = domain.goal_states(*list(reference_campus.offices.values())[seed])
    allowed = np.ones((domain.n_states, N_ACTIONS, N_LEVELS), dtype=bool)
    model = build_cas(domain, feedback, allowed, goals, int(goals[0]))
    values = plan(model).values.copy()
    values[rng.integers(0, domain.n_states, 5)] = np.inf  # states a plan cannot leave
    states = np.repeat(np.arange(domain.n_states), N_ACTIONS)
    actions = np.tile(np.arange(N_ACTIONS), domain.n_states)
    expected = all_level_q(model, values)[states, actions]
    got = cas_module.pair_q(domain, feedback, values, states, actions)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(expected))
    finite = np.isfinite(expected)
    assert finite.mean() > 0.25  # a third of the pairs: the rest face walls or lead to the dead ends
    np.testing.assert_allclose(got[finite], expected[finite], rtol=1e-12, atol=1e-9)
