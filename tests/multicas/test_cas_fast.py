"""Tests of multicas._cas_fast against the straightforward implementation, bit for bit.

build_cas fills a per-domain cached sparsity pattern and plan() leaves the "twin" levels out of the
sweeps; both must give exactly what the COO build of Eq. (1) and a full-sweep value iteration give.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest
from reference_solver import assert_plans_match, reference_build, reference_level_q

from multicas import _cas_fast
from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus, load_campus
from multicas.cas import N_CAS_ACTIONS, all_level_q, build_cas, no_feedback, plan
from multicas.domain import DomainModel, build_domain
from multicas.ssp import SSP
from multicas.types import N_LEVELS


def random_case(domain: DomainModel, rng: np.random.Generator, kind: int) -> tuple[np.ndarray, np.ndarray]:
    """Feedback and allowed levels: obstacle feedback random (0 and 1 included), kappa random, some bans;
    kind 2 also perturbs unflagged state-actions and kind 3 uses arbitrary allowed masks."""
    feedback = no_feedback(domain.n_states)
    flagged = domain.flagged
    feedback[flagged] = rng.choice([0.0, 0.3, 0.95, 1.0, rng.uniform()], (int(flagged.sum()), 2))
    if kind >= 2:
        some = rng.random(flagged.shape) < 0.05
        feedback[some] = rng.uniform(0.0, 1.0, (int(some.sum()), 2))
    kappa = initial_allowed_levels(flagged)
    kappa[flagged] = rng.integers(0, N_LEVELS, int(flagged.sum()))
    allowed = level_mask(kappa)
    allowed[rng.random(flagged.shape) < 0.03, 1:] = False  # bans after a refusal
    if kind == 3:
        allowed = rng.random(allowed.shape) < 0.8
        allowed[..., 0] |= ~allowed.any(axis=2)
    return feedback, allowed


@pytest.mark.parametrize("name", ["reference", "large", "small"])
def test_fast_build_and_plan_equal_the_reference_bit_for_bit(name: str) -> None:
    campus = load_campus(name)
    domain = build_domain(campus)
    offices = sorted(campus.offices)
    rng = np.random.default_rng(sum(map(ord, name)))
    costs = [CostModel(), CostModel(human_cost=(1.0, 0.0, 0.0, 0.0), override_cost=0.0)]  # the second: ties
    previous = None
    for case in range(8):
        feedback, allowed = random_case(domain, rng, case % 4)
        if case == 5:
            feedback = feedback.astype(np.float32)  # the arithmetic follows the input's dtype, as the reference's does
        model = costs[case % 2]
        goals = domain.goal_states(*campus.offices[offices[case % len(offices)]])
        start = domain.cell_state(*campus.offices[offices[(case + 3) % len(offices)]])
        ssp = build_cas(domain, feedback, allowed, goals, start, model)
        matrix, cost = reference_build(domain, feedback, model)
        for part in ("indptr", "indices", "data"):
            np.testing.assert_array_equal(getattr(ssp.transitions, part), getattr(matrix, part))
        np.testing.assert_array_equal(ssp.costs, cost)
        reference = SSP(matrix, cost, goals, start, allowed.reshape(domain.n_states, N_CAS_ACTIONS).copy())
        assert_plans_match(ssp, reference)
        if previous is not None:  # warm start, as a replan does
            assert_plans_match(ssp, reference, previous)
        previous = plan(ssp).values
        # A replan that changes a few feedback values only reuses the cached pattern and grid shape.
        obstacles = rng.choice(domain.obstacle_states, 5, replace=False)
        feedback[obstacles, domain.obstacle_action[obstacles]] = rng.uniform(0.05, 0.99, (5, 2))
        ssp = build_cas(domain, feedback, allowed, goals, start, model)
        reference = SSP(*reference_build(domain, feedback, model), goals, start, ssp.allowed.copy())
        assert_plans_match(ssp, reference, previous)


def test_fast_path_keeps_dead_ends_infinite(line_campus: Callable[[str], Campus]) -> None:
    """a D b where the door can only be opened at level 1 and the human never approves: a is a dead end."""
    domain = build_domain(line_campus("D"))
    feedback = no_feedback(domain.n_states)
    feedback[domain.flagged] = (0.0, 1.0)
    allowed = level_mask(initial_allowed_levels(domain.flagged))
    allowed[domain.flagged, 0] = False
    goals = domain.goal_states(0, 2)
    ssp = build_cas(domain, feedback, allowed, goals, domain.cell_state(0, 2))
    result = plan(ssp)
    reference = SSP(*reference_build(domain, feedback), goals, ssp.start, ssp.allowed.copy())
    assert_plans_match(ssp, reference)
    assert np.isinf(result.values[domain.cell_state(0, 0)])
    assert np.isfinite(result.values[domain.cell_state(0, 2)])
    # The Q of every level (into the dead end too) is the sparse formula's, bit for bit.
    q = all_level_q(ssp, result.values)
    np.testing.assert_array_equal(q, reference_level_q(ssp, result.values))
    assert np.isinf(q).any()
    assert np.isfinite(q).any()
    # Allowing level 0 again makes every state live: the cached dead-end set must not be reused.
    allowed[domain.flagged, 0] = True
    ssp = build_cas(domain, feedback, allowed, goals, ssp.start)
    reference = SSP(*reference_build(domain, feedback), goals, ssp.start, ssp.allowed.copy())
    assert_plans_match(ssp, reference)
    assert np.isfinite(plan(ssp).values).all()


def test_fast_path_follows_changes_to_the_ssp_and_falls_back_for_unusual_domains(reference_campus: Campus) -> None:
    domain = build_domain(reference_campus)
    rng = np.random.default_rng(5)
    feedback, allowed = random_case(domain, rng, 1)
    goals = domain.goal_states(*reference_campus.offices["t"])
    start = domain.cell_state(*reference_campus.offices["b"])
    ssp = build_cas(domain, feedback, allowed, goals, start)
    # The allowed mask and costs are read when planning: changing them after the build is honoured.
    states = domain.obstacle_states
    actions = domain.obstacle_action[states]
    ssp.allowed[states, actions * N_LEVELS + 3] = True
    ssp.allowed[states[:20], actions[:20] * N_LEVELS + 0] = False
    ssp.costs[:, 3::N_LEVELS] += 0.5
    reference = SSP(ssp.transitions.copy(), ssp.costs.copy(), goals, start, ssp.allowed.copy())
    assert_plans_match(ssp, reference)
    # A replaced matrix is planned by the generic solver.
    ssp.transitions = reference.transitions.copy()
    assert_plans_match(ssp, reference)
    # A domain whose tau is not a subset of T has no cached pattern: the generic build is used.
    odd_tau = domain.human_transitions.copy()
    assert odd_tau.indptr[1] == 1  # state 0, north: one successor
    assert domain.transitions.indptr[1] == 1
    odd_tau.indices[0] = (domain.transitions.indices[0] + 1) % domain.n_states
    odd = dataclasses.replace(domain, human_transitions=odd_tau)
    assert _cas_fast.layout_of(odd) is None
    assert _cas_fast.layout_of(domain) is not None
    ssp = build_cas(odd, feedback, allowed, goals, start)
    matrix, cost = reference_build(odd, feedback)
    for part in ("indptr", "indices", "data"):
        np.testing.assert_array_equal(getattr(ssp.transitions, part), getattr(matrix, part))
    assert_plans_match(ssp, SSP(matrix, cost, goals, start, ssp.allowed.copy()))
