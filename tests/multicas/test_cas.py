"""Tests of multicas.cas: hand-computed CAS values, Eq. (1) term by term, allowed levels, level-optimality."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_solver import assert_same_plan, reference_build, reference_solve

from multicas import cas as cas_module
from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus, load_campus
from multicas.cas import (
    N_CAS_ACTIONS,
    CASModel,
    all_level_q,
    build_cas,
    competence,
    level_optimality,
    no_feedback,
    obstacle_level_optimality,
    plan,
    truth_allowed,
)
from multicas.domain import DomainModel, build_domain, complete_features
from multicas.planning import Solution, solve
from multicas.ssp import SSP
from multicas.types import ACTION_INDEX, ACTIONS, CROSS, N_ACTIONS, N_LEVELS, OPEN, WAIT
from operators.pool import load_pool

EAST, WEST = ACTION_INDEX["east"], ACTION_INDEX["west"]

#: A one-row campus "a <token> b": office, one obstacle, office.
LINE_CAMPUS = """
name = "line"
grid = "a {token} b"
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
at = [0, 1]
region = "{region}"
"""


def line_campus(tmp_path: Path, token: str) -> Campus:
    path = tmp_path / f"line_{token}.toml"
    path.write_text(LINE_CAMPUS.format(token=token, region="b1" if token == "D" else "r1"), encoding="utf-8")
    return load_campus(path)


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
    tmp_path: Path, kappa: int, approve: float, no_override: float, v_door: float, level: int
) -> None:
    domain = build_domain(line_campus(tmp_path, "D"))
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


def test_hand_computed_crosswalk_cas(tmp_path: Path) -> None:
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
    domain = build_domain(line_campus(tmp_path, "C"))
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


# ----------------------------------------------------------------- the fast path against a reference
# build_cas fills a per-domain cached sparsity pattern and plan() leaves the "twin" levels out of the
# sweeps; both must give exactly (bit for bit) what the straightforward implementation gives.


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
            feedback = feedback.astype(np.float32)  # the arithmetic follows the input's dtype, as before
        model = costs[case % 2]
        goals = domain.goal_states(*campus.offices[offices[case % len(offices)]])
        start = domain.cell_state(*campus.offices[offices[(case + 3) % len(offices)]])
        ssp = build_cas(domain, feedback, allowed, goals, start, model)
        matrix, cost = reference_build(domain, feedback, model)
        for part in ("indptr", "indices", "data"):
            np.testing.assert_array_equal(getattr(ssp.transitions, part), getattr(matrix, part))
        np.testing.assert_array_equal(ssp.costs, cost)
        reference = SSP(matrix, cost, goals, start, allowed.reshape(domain.n_states, N_CAS_ACTIONS).copy())
        assert_same_plan(plan(ssp), reference_solve(reference))
        if previous is not None:  # warm start, as a replan does
            assert_same_plan(plan(ssp, warm_start=previous), reference_solve(reference, previous))
        previous = plan(ssp).values
        # A replan that changes a few feedback values only reuses the cached pattern and grid shape.
        obstacles = rng.choice(domain.obstacle_states, 5, replace=False)
        feedback[obstacles, domain.obstacle_action[obstacles]] = rng.uniform(0.05, 0.99, (5, 2))
        ssp = build_cas(domain, feedback, allowed, goals, start, model)
        reference = SSP(*reference_build(domain, feedback, model), goals, start, ssp.allowed.copy())
        assert_same_plan(plan(ssp, warm_start=previous), reference_solve(reference, previous))


def test_fast_path_keeps_dead_ends_infinite(tmp_path: Path) -> None:
    """a D b where the door can only be opened at level 1 and the human never approves: a is a dead end."""
    domain = build_domain(line_campus(tmp_path, "D"))
    feedback = no_feedback(domain.n_states)
    feedback[domain.flagged] = (0.0, 1.0)
    allowed = level_mask(initial_allowed_levels(domain.flagged))
    allowed[domain.flagged, 0] = False
    goals = domain.goal_states(0, 2)
    ssp = build_cas(domain, feedback, allowed, goals, domain.cell_state(0, 2))
    result = plan(ssp)
    reference = SSP(*reference_build(domain, feedback), goals, ssp.start, ssp.allowed.copy())
    assert_same_plan(result, reference_solve(reference))
    assert np.isinf(result.values[domain.cell_state(0, 0)])
    assert np.isfinite(result.values[domain.cell_state(0, 2)])
    # Allowing level 0 again makes every state live: the cached dead-end set must not be reused.
    allowed[domain.flagged, 0] = True
    ssp = build_cas(domain, feedback, allowed, goals, ssp.start)
    reference = SSP(*reference_build(domain, feedback), goals, ssp.start, ssp.allowed.copy())
    assert_same_plan(plan(ssp), reference_solve(reference))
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
    assert_same_plan(plan(ssp), reference_solve(reference))
    # A replaced matrix is planned by the generic solver.
    ssp.transitions = reference.transitions.copy()
    assert_same_plan(plan(ssp), reference_solve(reference))
    # A domain whose tau is not a subset of T has no cached pattern: the generic build is used.
    odd_tau = domain.human_transitions.copy()
    assert odd_tau.indptr[1] == 1  # state 0, north: one successor
    assert domain.transitions.indptr[1] == 1
    odd_tau.indices[0] = (domain.transitions.indices[0] + 1) % domain.n_states
    odd = dataclasses.replace(domain, human_transitions=odd_tau)
    assert cas_module._layout(odd) is None
    assert cas_module._layout(domain) is not None
    ssp = build_cas(odd, feedback, allowed, goals, start)
    matrix, cost = reference_build(odd, feedback)
    for part in ("indptr", "indices", "data"):
        np.testing.assert_array_equal(getattr(ssp.transitions, part), getattr(matrix, part))
    assert_same_plan(plan(ssp), reference_solve(SSP(matrix, cost, goals, start, ssp.allowed.copy())))


def test_the_model_owns_its_matrix_and_plans_generically_once_it_is_replaced(
    reference_campus: Campus, monkeypatch: pytest.MonkeyPatch
) -> None:
    domain = build_domain(reference_campus)
    feedback, allowed = random_case(domain, np.random.default_rng(11), 1)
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
    assert_same_plan(fast, reference)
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
    assert_same_plan(plan(model), reference)
    assert generic == []
    # A plain SSP with the same matrix is planned by the generic solver, with the same result.
    plain = SSP(matrix, model.costs, goals, start, model.allowed)
    assert_same_plan(plan(plain), reference)
    assert generic == [plain]
    # Replacing one of the matrix's arrays (here by an edited copy of the data) is followed by the generic
    # solver: halving the probabilities of the start's chosen row makes that row, and so the start, cheaper.
    chosen = start * N_CAS_ACTIONS + int(fast.action[start]) * N_LEVELS + int(fast.level[start])
    edited = matrix.data.copy()
    edited[matrix.indptr[chosen] : matrix.indptr[chosen + 1]] *= 0.5
    matrix.data = edited
    assert not model.has_built_matrix()
    replanned = plan(model)
    assert_same_plan(replanned, reference_solve(SSP(matrix.copy(), model.costs, goals, start, model.allowed)))
    assert replanned.values[start] < fast.values[start]
    assert generic == [plain, model]


def test_competence_uses_the_same_solution_as_the_reference(reference_truth: tuple[DomainModel, np.ndarray]) -> None:
    complete, truth_fb = reference_truth
    goals = complete.goal_states(0, 9)
    truth = competence(complete, truth_fb, goals, int(goals[0]))
    allowed = truth_allowed(complete.flagged, truth_fb)
    matrix, cost = reference_build(complete, truth_fb)
    reference = SSP(matrix, cost, goals, int(goals[0]), allowed.reshape(complete.n_states, N_CAS_ACTIONS).copy())
    values = reference_solve(reference)[0]
    expected = np.where(allowed, all_level_q(reference, values), np.inf)
    np.testing.assert_array_equal(truth.q, expected)
