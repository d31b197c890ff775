"""Tests of multicas.runtime.evaluation: robots' plans scored against the operators' truth on the small campus."""

from __future__ import annotations

import math

import numpy as np
import pytest

from multicas.agent import CASAgent
from multicas.autonomy import CostModel
from multicas.campus import Campus, load_campus
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile
from multicas.runtime.evaluation import BASELINES, Evaluator, plan_report
from operators.pool import load_pool


@pytest.fixture(scope="module")
def campus() -> Campus:
    return load_campus("small")


@pytest.fixture(scope="module")
def evaluator(campus: Campus) -> Evaluator:
    return Evaluator(campus, load_pool("paper", campus), CostModel())


def agent(campus: Campus, evaluator: Evaluator, learner: str = "cas") -> CASAgent:
    robot = CASAgent("robot_0", 0, campus, profile_factory=CountsProfile, rng=np.random.default_rng(0))
    evaluator.make_baseline(robot, learner)
    return robot


def start(campus: Campus, robot: CASAgent, evaluator: Evaluator) -> tuple[tuple[int, int], int]:
    """Begin an episode from office a to office b in the morning; returns (goal, complete start state)."""
    pose, goal, context = (*campus.offices["a"], 0, ""), campus.offices["b"], {"time_of_day": "morning"}
    robot.begin_episode(0, pose, goal, context)
    return goal, evaluator.complete_state(pose, context)


def test_the_oracle_has_no_regret_and_the_competent_level_everywhere(campus: Campus, evaluator: Evaluator) -> None:
    oracle = agent(campus, evaluator, "oracle")
    assert not oracle.learning
    assert oracle.domain is evaluator.complete  # handed the truth, on the runtime side of the boundary
    goal, here = start(campus, oracle, evaluator)
    scores = evaluator.score(oracle, goal, here, {here})
    assert scores.regret == pytest.approx(0.0, abs=1e-9)
    assert scores.obstacle == 1.0
    assert scores.all_states == 1.0
    assert math.isnan(scores.visited)  # the office is no obstacle state: nothing visited to score
    assert evaluator.task_regret(oracle) == pytest.approx(0.0, abs=1e-9)


def test_a_robot_that_knows_nothing_yet_has_regret_and_scores_below_the_oracle(
    campus: Campus, evaluator: Evaluator
) -> None:
    learner = agent(campus, evaluator)
    assert learner.learning
    goal, here = start(campus, learner, evaluator)
    scores = evaluator.score(learner, goal, here, set())
    assert scores.regret > 0.0
    assert 0.0 <= scores.obstacle < 1.0
    assert 0.0 < scores.all_states < 1.0
    assert evaluator.task_regret(learner) > 0.0
    assert repr(evaluator.score(learner, goal, here, set())) == repr(scores)  # scoring changes nothing (NaN-safe)


def test_the_never_learning_baselines_are_scored_on_the_same_task(campus: Campus, evaluator: Evaluator) -> None:
    assert BASELINES == ("level0", "initial")
    learner = agent(campus, evaluator)
    goal, here = start(campus, learner, evaluator)
    level0 = evaluator.score_baseline("level0", 0, goal, here, set())
    initial = evaluator.score_baseline("initial", 0, goal, here, set())
    assert repr(evaluator.score_baseline("level0", 0, goal, here, set())) == repr(level0)  # cached, NaN-safe
    assert level0.regret >= 0.0
    assert initial.regret == pytest.approx(evaluator.score(learner, goal, here, set()).regret)  # nothing learnt yet
    assert level0.obstacle > initial.obstacle  # handing every obstacle to the human is competent where it is asked
    with pytest.raises(ConfigError, match="unknown baseline 'oracle'"):
        evaluator.score_baseline("oracle", 0, (2, 14), here, set())


def test_frozen_baselines_keep_their_kappa(campus: Campus, evaluator: Evaluator) -> None:
    level0 = agent(campus, evaluator, "level0")
    assert not level0.learning
    assert (level0.allowed_levels[level0.domain.flagged] == 0).all()
    initial = agent(campus, evaluator, "initial")
    fresh = agent(campus, evaluator, "cas")
    assert not initial.learning
    assert fresh.learning
    assert (initial.allowed_levels == fresh.allowed_levels).all()
    with pytest.raises(ConfigError, match="unknown learner 'sage'"):
        evaluator.make_baseline(fresh, "sage")


def test_scoring_needs_a_plan_and_projections_are_kept_per_domain(campus: Campus, evaluator: Evaluator) -> None:
    robot = agent(campus, evaluator)
    with pytest.raises(ConfigError, match="robot_0: scoring needs a plan"):
        evaluator.score(robot, campus.offices["b"], 0, set())
    projection = evaluator.projection(robot.domain)
    assert evaluator.projection(robot.domain) is projection
    assert projection.shape == (evaluator.complete.n_states,)
    assert (evaluator.projection(evaluator.complete) == np.arange(evaluator.complete.n_states)).all()


def test_warming_the_truth_solves_it_ahead_and_changes_no_score(campus: Campus) -> None:
    """The world warms its evaluator while its agent processes start: every office's chi and baselines are
    solved then, and a start scored afterwards is scored exactly as by an evaluator that was never warmed."""
    pool = load_pool("default", campus)  # several operators: every robot has the mixture of the pool as truth
    cold, warm = Evaluator(campus, pool, CostModel()), Evaluator(campus, pool, CostModel())
    warm.warm(range(4))
    offices = list(campus.offices.values())
    assert len(warm.truth._cache) == len(offices)  # one mixture of operators, every office
    assert len(warm._baseline_values) == len(BASELINES) * len(offices)
    robot = agent(campus, cold)
    goal, here = start(campus, robot, cold)
    for evaluator in (cold, warm):
        report = plan_report(robot, checkpoint=True)
        got = evaluator.start(0, "robot_0", 0, goal, here, {here}, ("a", "b"), report)
        assert repr(got) == repr(cold.start(0, "robot_0", 0, goal, here, {here}, ("a", "b"), report))  # NaN-safe
