"""The level a learning robot would use for each obstacle action (:meth:`CASAgent.policy`), read off a robot
in the middle of learning: optimism counts only where the robot acts on it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import numpy as np
import pytest

from multicas.agent import CASAgent
from multicas.campus import Campus
from multicas.competence import PlanPolicy
from multicas.feedback import CountsProfile
from multicas.runtime import RunConfig, run
from multicas.runtime.robots import LocalRobots, build_local
from operators.pool import OperatorPool


@pytest.fixture(scope="module")
def learner() -> CASAgent:
    """One robot after 60 episodes on the reference campus (counts profile): scarce contexts everywhere."""
    kept: list[LocalRobots] = []

    def robots(config: RunConfig, campus: Campus, pool: OperatorPool, run_name: str, names: list[str]) -> LocalRobots:
        kept.append(build_local(config, campus, pool, run_name, names))
        return kept[-1]

    config = RunConfig(campus="reference", robots=1, episodes=60, seed=1, profile="counts", transport="memory")
    run(config, progress=False, robots_factory=robots)
    return next(iter(kept[0].agents.values()))


def _goals(agent: CASAgent) -> list[tuple[int, int]]:
    return list(agent.campus.offices.values())[:4]


@contextmanager
def _mode(agent: CASAgent, mode: str) -> Iterator[CASAgent]:
    """``agent`` exploring in ``mode`` for a while (optimistic and directed plan with the same lambda; off
    plans on the estimate, so the belief is recomputed both ways)."""
    explore = agent.settings.explore
    agent.settings = replace(agent.settings, explore=replace(explore, mode=mode))
    agent._believe()
    try:
        yield agent
    finally:
        agent.settings = replace(agent.settings, explore=explore)
        agent._believe()


def test_optimism_counts_only_on_the_choices_the_plan_makes(learner: CASAgent) -> None:
    """The obstacle levels are those of a plan that is optimistic on its chosen pairs only and plans every
    other pair with the estimate: the same values, the same policy, and the hope of an action the robot does
    not take gone from the level it would use."""
    hopeful_levels = 0
    with _mode(learner, "optimistic") as agent:
        n = agent.domain.n_states
        for goal in _goals(agent):
            optimistic = agent.plan_for(goal)
            chosen = agent.belief.mean.copy()
            pairs = (np.arange(n), optimistic.action)
            chosen[pairs] = agent.feedback[pairs]
            only_chosen = agent.plan_for(goal, chosen)
            np.testing.assert_allclose(only_chosen.values, optimistic.values, rtol=1e-6)
            np.testing.assert_array_equal(only_chosen.action, optimistic.action)
            policy = agent.policy(optimistic)
            np.testing.assert_array_equal(
                policy.obstacle_level, PlanPolicy.of(only_chosen, agent.domain).obstacle_level
            )
            np.testing.assert_array_equal(policy.action, optimistic.action)
            np.testing.assert_array_equal(policy.level, optimistic.level)
            hopeful_levels += int(
                (PlanPolicy.of(optimistic, agent.domain).obstacle_level != policy.obstacle_level).sum()
            )
    assert hopeful_levels > 0  # the hope of untaken obstacle actions did change levels: the test bites


def test_where_directed_asking_would_ask_the_level_is_a_question(learner: CASAgent) -> None:
    """The vectorised rule agrees with :meth:`CASAgent.act`'s, state by state."""
    agent = learner
    assert agent.settings.explore.mode == "directed"
    asked = 0
    for goal in _goals(agent):
        robot_plan = agent.plan_for(goal)
        policy = agent.policy(robot_plan)
        with _mode(agent, "optimistic"):
            without = agent.policy(robot_plan)
        kept_plan, agent.current_plan = agent.current_plan, robot_plan
        try:
            for s in np.flatnonzero(agent.domain.obstacle_action >= 0):
                o = int(agent.domain.obstacle_action[s])
                if agent._directed(int(s), int(robot_plan.action[s]), int(robot_plan.level[s])) == (o, 1):
                    asked += 1
                    assert policy.obstacle_level[s] == 1
                else:
                    assert policy.obstacle_level[s] == without.obstacle_level[s]
        finally:
            agent.current_plan = kept_plan
    assert asked > 0


def test_a_robot_planning_on_its_estimate_is_scored_on_its_plan(learner: CASAgent) -> None:
    """Mode off (the paper) and a frozen robot (a baseline) read the plan's own least-Q levels."""
    goal = _goals(learner)[0]
    with _mode(learner, "off") as agent:
        robot_plan = agent.plan_for(goal)
        np.testing.assert_array_equal(
            agent.policy(robot_plan).obstacle_level, PlanPolicy.of(robot_plan, agent.domain).obstacle_level
        )
    frozen = CASAgent("robot_9", 9, learner.campus, profile_factory=CountsProfile, rng=np.random.default_rng(0))
    frozen.freeze(domain=learner.domain, feedback=learner.feedback, allowed_levels=learner.allowed_levels)
    robot_plan = frozen.plan_for(goal)
    assert frozen.feedback is not frozen.belief.mean  # an optimistic lambda, but frozen
    np.testing.assert_array_equal(
        frozen.policy(robot_plan).obstacle_level, PlanPolicy.of(robot_plan, frozen.domain).obstacle_level
    )
