"""The CAS agent: planning across contexts, feature updates, bans after a refusal."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from multicas.agent import CASAgent
from multicas.campus import load_campus
from multicas.errors import ConfigError
from multicas.exploration import ExploreSettings
from multicas.feedback import CountsProfile
from multicas.types import N_LEVELS, AnswerStatus, CostParts, Pose, StepInfo


def _agent() -> CASAgent:
    campus = load_campus("small")
    return CASAgent("robot_0", 0, campus, profile_factory=CountsProfile, rng=np.random.default_rng(0))


def _start(agent: CASAgent) -> None:
    campus = agent.campus
    start, goal = campus.offices["a"], campus.offices["j"]
    agent.begin_episode(0, (*start, -1, ""), goal, {"time_of_day": "morning"})


def test_a_global_feature_update_keeps_a_plan_for_every_context():
    agent = _agent()
    _start(agent)
    assert agent.current_plan is not None
    before = agent.current_plan.values[agent.domain.obstacle_states]
    assert np.isfinite(before).all()
    kappa_before = agent.allowed_levels.copy()
    assert agent.set_active_features({**agent.active, "global": ("time_of_day",)}, version=1)
    assert agent.domain.n_states == 3 * len(kappa_before)
    # learned kappa carried over: every new state keeps the kappa of the state it refines
    np.testing.assert_array_equal(agent.allowed_levels, np.tile(kappa_before, (3, 1)))
    _start(agent)
    values = agent.current_plan.values[agent.domain.obstacle_states]
    assert np.isfinite(values).all()  # the goal exists in all three contexts
    assert len(agent.goals) == 3


def test_a_global_feature_found_at_one_kind_splits_the_states_but_only_that_kind_reads_it():
    agent = _agent()
    _start(agent)
    n_before = agent.domain.n_states
    doors = agent.profile_features("open")
    update = {**agent.active, "crosswalk": (*agent.active["crosswalk"], "time_of_day")}
    assert agent.set_active_features(update, version=1)
    assert agent.domain.n_states == 3 * n_before  # the robot tells the times of day apart everywhere
    assert agent.profile_features("open") == doors  # but the door contexts do not split by them
    assert agent.profile_features("cross") == (*update["crosswalk"],)
    _start(agent)
    assert np.isfinite(agent.current_plan.values[agent.domain.obstacle_states]).all()
    # Read by every kind once listed under "global": listed there once, not under a kind any more.
    assert agent.set_active_features({**agent.active, "global": ("time_of_day",)}, version=2)
    assert "time_of_day" not in agent.active["crosswalk"]
    assert agent.profile_features("open") == (*doors, "time_of_day")
    # The states never lose a global feature once split by it.
    with pytest.raises(ConfigError, match="may not remove global features"):
        agent.set_active_features({**agent.active, "global": ()}, version=3)


def test_an_older_or_equal_feature_version_is_ignored():
    agent = _agent()
    update = {**agent.active, "door": (*agent.active["door"], "size")}
    assert agent.set_active_features(update, version=2)
    assert not agent.set_active_features({**update, "door": ("region", "state")}, version=2)
    assert "size" in agent.active["door"]


def test_a_feature_update_that_drops_a_discovered_feature_refits_and_keeps_kappa():
    """Discovery can be undone (a proxy made redundant by the cause): the robot drops the feature, keeps its
    learned kappa (kind features do not change the states) and refits its profiles without the feature."""
    agent = _agent()
    _start(agent)
    campus = agent.campus
    door = next(at for at, ob in campus.obstacles.items() if ob.kind == "door")
    pose = (*door, 1, "closed")
    features = {**campus.obstacles[door].features, "state": "closed"}
    agent._last = (agent.state_of(pose, agent.globals), 4, 1)
    agent.observe(_info(signal="approve", action="open", step=1, features=features, pose=pose), -3.0)
    agent.refit()
    grown = {**agent.active, "door": (*agent.active["door"], "color", "size")}
    assert agent.set_active_features(grown, version=1)
    assert {"color", "size"} <= set(agent.profiles["open"].features)
    agent.allowed_levels[agent.domain.obstacle_states[0]] = 7  # something learned
    kappa = agent.allowed_levels.copy()
    shrunk = {**grown, "door": tuple(f for f in grown["door"] if f != "color")}
    assert agent.set_active_features(shrunk, version=2)
    assert "color" not in agent.active["door"]
    assert "color" not in agent.profiles["open"].features  # refitted on the remaining features
    np.testing.assert_array_equal(agent.allowed_levels, kappa)
    _start(agent)
    assert np.isfinite(agent.current_plan.values[agent.domain.obstacle_states]).all()


def _info(*, signal: str, action: str, step: int, features: dict[str, str], pose: Pose) -> StepInfo:
    """What the env reports after an operator answered ``signal`` at level 1."""
    return StepInfo(
        signal=signal,
        operator="op",
        status=AnswerStatus.OK,
        action=action,
        level=1,
        cost=CostParts(domain=1.0, autonomy=0.0, human=2.0),
        features=features,
        pose=pose,
        globals={},
        waited=False,
        step=step,
        at_goal=False,
    )


def test_a_disapproval_bans_the_asking_levels_for_the_episode_and_replans():
    agent = _agent()
    _start(agent)
    campus = agent.campus
    door = next(at for at, ob in campus.obstacles.items() if ob.kind == "door")
    pose = (*door, 1, "closed")
    agent.act(pose)
    s = agent.state_of(pose, agent.globals)
    agent._last = (s, 4, 1)  # open at level 1
    info = _info(signal="disapprove", action="open", step=3, features={"region": "b1", "state": "closed"}, pose=pose)
    record = agent.observe(info, -3.0)
    assert record is not None
    assert record.signal == "disapprove"
    assert len(agent.log) == 1
    assert agent.current_plan is not None
    assert not (agent.current_plan.action[s] == 4 and agent.current_plan.level[s] > 0)


def test_a_signal_on_a_move_is_counted_but_not_learned_from():
    agent = _agent()
    _start(agent)
    pose = (*agent.campus.offices["a"], -1, "")
    agent.act(pose)
    s = agent.state_of(pose, agent.globals)
    agent._last = (s, 0, 1)  # north at level 1
    info = _info(signal="approve", action="north", step=1, features={}, pose=pose)
    assert agent.observe(info, -3.0) is None
    assert agent.stats.signals == 1
    assert len(agent.log) == 0


def _passed_by(agent: CASAgent) -> tuple[int, int, float]:
    """An obstacle state where the plan does something else than ask, its obstacle action and what asking
    there costs more than the plan's choice."""
    plan = agent.current_plan
    assert plan is not None
    for s in agent.domain.obstacle_states:
        o = int(agent.domain.obstacle_action[s])
        gap = float(plan.q[s, o, 1] - plan.values[s])
        if np.isfinite(gap) and gap > 0 and (plan.action[s] != o or plan.level[s] == 0):
            return int(s), o, gap
    raise AssertionError("no obstacle state where the plan passes the question by")


def _started_passing_by() -> tuple[CASAgent, int, int, float, tuple[int, int]]:
    """A started agent, a state where its plan passes a question by (:func:`_passed_by`), and the plan's
    (action, level) there."""
    agent = _agent()
    _start(agent)
    s, o, gap = _passed_by(agent)
    plan = agent.current_plan
    assert plan is not None
    return agent, s, o, gap, (int(plan.action[s]), int(plan.level[s]))


def test_directed_asking_asks_at_a_scarce_obstacle_the_plan_passes_by():
    agent, s, o, gap, chosen = _started_passing_by()
    assert agent.belief.answers[s, o, 0] == 0  # nothing asked yet: scarce
    near = replace(agent.settings, explore=ExploreSettings(mode="directed", ask_margin=gap + 0.5))
    far = replace(agent.settings, explore=ExploreSettings(mode="directed", ask_margin=gap / 2))
    agent.settings = near
    assert agent._directed(s, *chosen) == (o, 1)  # worth a question: ask at level 1
    agent.settings = far
    assert agent._directed(s, *chosen) == chosen  # too costly a detour: follow the plan
    agent.settings = replace(near, explore=ExploreSettings(mode="optimistic", ask_margin=gap + 0.5))
    pose = (*agent.domain.states[s][1:4], agent.domain.states[s][4])
    assert agent.act(pose) == chosen[0] * N_LEVELS + chosen[1]  # other modes never ask on their own
    # Once the context has `until` answers at level 1 it is no longer scarce, and a refusal this episode
    # (a ban: Q inf) ends the questions too.
    agent.settings = replace(near, explore=ExploreSettings(mode="directed", ask_margin=gap + 0.5, until=0))
    assert agent._directed(s, *chosen) == chosen
    agent.settings = near
    agent._ban[s, o, 1:] = True
    agent.replan(s)
    assert agent._directed(s, int(agent.current_plan.action[s]), int(agent.current_plan.level[s]))[0:2] != (o, 1)


def test_an_answer_the_fleet_shares_is_worth_more_and_a_context_raised_to_level_3_is_not_asked():
    agent, s, o, gap, chosen = _started_passing_by()
    alone = ExploreSettings(mode="directed", ask_margin=gap / 2)
    agent.settings = replace(agent.settings, explore=alone)
    assert agent._directed(s, *chosen) == chosen  # for one robot the detour costs more than the answer is worth
    agent.settings = replace(agent.settings, explore=replace(alone, shared_by=3))
    assert agent._directed(s, *chosen) == (o, 1)  # its answer teaches three robots: worth asking
    # Once kappa has reached level 3 there (the raising gate passed) a level-1 answer changes no level the
    # robot uses: it is not asked, however scarce the level-1 answers.
    assert agent.belief.answers[s, o, 0] < agent.settings.explore.until
    agent.allowed_levels[s, o] = N_LEVELS - 1
    assert agent._directed(s, *chosen) == chosen
