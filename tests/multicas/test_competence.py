"""Tests of multicas.competence: the truth's allowed levels, chi, level-optimality and policy regret."""

from __future__ import annotations

import numpy as np
import pytest
from reference_solver import reference_build, reference_solve

from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus
from multicas.cas import N_CAS_ACTIONS, all_level_q, build_cas, no_feedback, plan
from multicas.competence import (
    competence,
    executed_policy,
    level_optimality,
    obstacle_level_optimality,
    policy_regret,
    policy_values,
    truth_allowed,
)
from multicas.domain import DomainModel, build_domain, complete_features
from multicas.ssp import SSP
from multicas.types import ACTIONS
from operators.pool import load_pool


def test_truth_allowed_gates_level_3_only_on_flagged_state_actions() -> None:
    flagged = np.array([[True, False], [True, False]])
    feedback = np.ones((2, 2, 2))
    feedback[0, 0] = (0.1, 0.95)  # exactly at the gate: allowed
    feedback[1, 0] = (0.99, 0.949)  # just below: not allowed
    feedback[:, 1] = (0.0, 0.0)  # unflagged: every level, whatever the array says
    allowed = truth_allowed(flagged, feedback)
    assert allowed[..., :3].all()
    assert allowed[:, :, 3].tolist() == [[True, True], [False, True]]


def true_feedback_array(complete: DomainModel, campus: Campus) -> np.ndarray:
    """The paper pool's exact P(yes) for each complete obstacle state's obstacle action, at both levels."""
    pool = load_pool("paper", campus)
    feedback = no_feedback(complete.n_states)
    for s in complete.obstacle_states:
        a = int(complete.obstacle_action[s])
        features = complete.features(int(s))
        feedback[s, a, :] = np.mean([op.p_yes(ACTIONS[a], features) for op in pool.operators])
    return feedback


def pooled_feedback(robot: DomainModel, complete: DomainModel, truth: np.ndarray) -> np.ndarray:
    """What a robot with only its active features can learn at best: P(yes) averaged over the complete
    obstacle states that look the same to it (same action and active feature values)."""
    projection = robot.project(complete)
    groups: dict[tuple[int, tuple[tuple[str, str], ...]], list[int]] = {}
    for s in complete.obstacle_states:
        r = int(projection[s])
        key = (int(robot.obstacle_action[r]), tuple(sorted(robot.features(r).items())))
        groups.setdefault(key, []).append(int(s))
    out = no_feedback(robot.n_states)
    for r in robot.obstacle_states:
        a = int(robot.obstacle_action[r])
        members = groups[(a, tuple(sorted(robot.features(int(r)).items())))]
        out[r, a, :] = truth[members, a, 0].mean()
    return out


@pytest.fixture(scope="module")
def reference_truth(reference_campus: Campus) -> tuple[DomainModel, np.ndarray]:
    complete = build_domain(reference_campus, complete_features(reference_campus))
    return complete, true_feedback_array(complete, reference_campus)


@pytest.mark.parametrize(("start", "goal"), [("b", "t"), ("a", "y"), ("m", "h")])
def test_true_feedback_and_all_causal_features_give_full_level_optimality(
    reference_campus: Campus, reference_truth: tuple[DomainModel, np.ndarray], start: str, goal: str
) -> None:
    complete, truth_fb = reference_truth
    assert len(complete.obstacle_states) == 3 * 212  # time of day multiplies the states
    goals = complete.goal_states(*reference_campus.offices[goal])
    s0 = complete.cell_state(*reference_campus.offices[start], complete.contexts[0])
    truth = competence(complete, truth_fb, goals, s0)
    # The robot: every feature active, the true lambda, kappa = the truth's allowed levels.
    robot = build_domain(reference_campus, complete_features(reference_campus))
    allowed = truth_allowed(robot.flagged, truth_fb)
    robot_plan = plan(build_cas(robot, truth_fb, allowed, goals, s0))
    projection = robot.project(complete)
    np.testing.assert_array_equal(projection, np.arange(complete.n_states))
    assert level_optimality(truth, projection, robot_plan) == 1.0
    actions = complete.obstacle_action[complete.obstacle_states]
    assert obstacle_level_optimality(truth, projection, robot_plan, actions) == 1.0
    # Sanity of the truth: every level is used somewhere, level 3 only where P(no override) >= .95.
    obstacle = complete.obstacle_states
    best = truth.best_level()[obstacle, complete.obstacle_action[obstacle]]
    p_yes = truth_fb[obstacle, complete.obstacle_action[obstacle], 1]
    assert (p_yes[best == 3] >= 0.95).all()
    assert set(best.tolist()) >= {0, 3}

    # Only the initial active features and the pooled feedback: clearly below 1.
    initial = build_domain(reference_campus)
    pooled = pooled_feedback(initial, complete, truth_fb)
    initial_goals = initial.goal_states(*reference_campus.offices[goal])
    initial_start = initial.cell_state(*reference_campus.offices[start])
    pooled_plan = plan(build_cas(initial, pooled, truth_allowed(initial.flagged, pooled), initial_goals, initial_start))
    score = level_optimality(truth, initial.project(complete), pooled_plan)
    assert 0.5 < score < 0.9
    # Scored on the obstacle action itself (no credit for routing around), the pooled robot does worse.
    action_score = obstacle_level_optimality(truth, initial.project(complete), pooled_plan, actions)
    assert action_score < score
    # With the initial kappa {0, 1} a robot can never act at level 3, so it misses every state whose chi is 3.
    asking = initial_allowed_levels(initial.flagged)
    asking_plan = plan(build_cas(initial, pooled, level_mask(asking), initial_goals, initial_start))
    q = truth.q[obstacle, actions, :]
    meaningful = np.isfinite(q.min(axis=1))
    share_chi3 = float((np.argmin(q, axis=1) == 3)[meaningful].mean())
    assert share_chi3 > 0
    assert obstacle_level_optimality(truth, initial.project(complete), asking_plan, actions) <= 1 - share_chi3


def test_level_optimality_counts_ties_and_subsets(reference_truth: tuple[DomainModel, np.ndarray]) -> None:
    complete, truth_fb = reference_truth
    goals = complete.goal_states(0, 9)  # office a
    truth = competence(complete, truth_fb, goals, int(goals[0]))
    allowed = truth_allowed(complete.flagged, truth_fb)
    robot_plan = plan(build_cas(complete, truth_fb, allowed, goals, int(goals[0])))
    identity = np.arange(complete.n_states)
    some = complete.obstacle_states[:10]
    assert level_optimality(truth, identity, robot_plan, states=some) == 1.0
    assert np.isnan(level_optimality(truth, identity, robot_plan, states=np.array([], dtype=np.int64)))
    # A plan forced to level 0 everywhere is level-optimal only where level 0 is the competence.
    forced = type(robot_plan)(robot_plan.solution, robot_plan.action, np.zeros_like(robot_plan.level))
    states = complete.obstacle_states
    at_zero = truth.level_optimal(states, robot_plan.action[states], np.zeros(len(states), dtype=np.int64))
    assert level_optimality(truth, identity, forced) == pytest.approx(at_zero.mean())
    assert 0.0 < at_zero.mean() < 1.0


def test_competence_uses_the_same_solution_as_the_reference(reference_truth: tuple[DomainModel, np.ndarray]) -> None:
    complete, truth_fb = reference_truth
    goals = complete.goal_states(0, 9)
    truth = competence(complete, truth_fb, goals, int(goals[0]))
    allowed = truth_allowed(complete.flagged, truth_fb)
    matrix, cost = reference_build(complete, truth_fb)
    reference = SSP(matrix, cost, goals, int(goals[0]), allowed.reshape(complete.n_states, N_CAS_ACTIONS).copy())
    values = reference_solve(reference)[0]
    expected = np.where(allowed, all_level_q(reference, values), np.inf)
    np.testing.assert_allclose(truth.q, expected, rtol=0, atol=1e-7)  # the same fixed point (see test_planning)


def _plan_with(domain: DomainModel, feedback: np.ndarray, kappa: np.ndarray, goals: np.ndarray):
    return plan(build_cas(domain, feedback, level_mask(kappa), goals, int(goals[0])))


def test_the_optimal_policy_has_no_regret_and_matches_v_star(reference_truth: tuple[DomainModel, np.ndarray]) -> None:
    complete, truth_fb = reference_truth
    goals = complete.goal_states(*complete.campus.offices["t"])
    truth = competence(complete, truth_fb, goals, int(goals[0]))
    kappa = np.where(truth_allowed(complete.flagged, truth_fb)[..., 3], 3, 2).astype(np.int8)
    oracle = _plan_with(complete, truth_fb, kappa, goals)
    values = policy_values(truth, oracle.action, oracle.level, CostModel())
    reachable = np.isfinite(truth.values)
    np.testing.assert_allclose(values[reachable], truth.values[reachable], rtol=1e-7, atol=1e-7)
    starts = np.flatnonzero(reachable & (truth.values > 0))
    assert np.abs(policy_regret(truth, values, starts)).max() < 1e-6


def test_never_learning_baselines_score_badly_on_regret_and_obstacle_lo_but_not_on_the_papers_metric(
    reference_truth: tuple[DomainModel, np.ndarray],
) -> None:
    """The old headline metric (all-states level-optimality) is passed by a robot that never learns."""
    complete, truth_fb = reference_truth
    campus = complete.campus
    robot = build_domain(campus)
    projection = robot.project(complete)
    actions = complete.obstacle_action[complete.obstacle_states]
    level0 = initial_allowed_levels(robot.flagged)
    level0[robot.flagged] = 0
    regrets, obstacle, paper = [], [], []
    for goal_office in ("t", "a", "m"):
        goals = complete.goal_states(*campus.offices[goal_office])
        truth = competence(complete, truth_fb, goals, int(goals[0]))
        baseline = _plan_with(
            robot, no_feedback(robot.n_states) * 0.5, level0, robot.goal_states(*campus.offices[goal_office])
        )
        action, level = executed_policy(projection, baseline)
        values = policy_values(truth, action, level, CostModel())
        starts = np.array([complete.cell_state(*campus.offices["b"], ctx) for ctx in complete.contexts])
        regrets.append(policy_regret(truth, values, starts).mean())
        obstacle.append(obstacle_level_optimality(truth, projection, baseline, actions, complete.heading_occurs))
        paper.append(level_optimality(truth, projection, baseline))
    assert min(paper) > 0.9  # the paper's metric: level 0 everywhere looks competent
    assert max(obstacle) < 0.8  # it is not: doors and crosswalks the human would approve are handed over
    assert min(regrets) > 0.05  # and it pays for that on the way


def test_acting_alone_where_the_human_would_override_is_charged_the_failure_cost(
    reference_truth: tuple[DomainModel, np.ndarray],
) -> None:
    complete, truth_fb = reference_truth
    goals = complete.goal_states(*complete.campus.offices["t"])
    truth = competence(complete, truth_fb, goals, int(goals[0]))
    reckless = np.full(complete.n_states, 3, dtype=np.int8)  # level 3 everywhere: never asks anyone
    oracle_kappa = np.where(truth_allowed(complete.flagged, truth_fb)[..., 3], 3, 2).astype(np.int8)
    oracle = _plan_with(complete, truth_fb, oracle_kappa, goals)
    level3 = _plan_with(complete, truth_fb, np.full_like(oracle_kappa, 3), goals)
    free = policy_values(truth, level3.action, reckless, CostModel(failure_cost=0.0))
    charged = policy_values(truth, level3.action, reckless, CostModel())
    start = int(complete.cell_state(*complete.campus.offices["b"], complete.contexts[0]))
    # Without the charge, acting alone everywhere would look better than the truth's own optimum.
    assert free[start] < truth.values[start] - 1e-9
    assert charged[start] > truth.values[start]
    assert policy_regret(truth, charged, np.array([start]))[0] > 0
    np.testing.assert_allclose(
        policy_values(truth, oracle.action, oracle.level, CostModel())[start], truth.values[start]
    )
