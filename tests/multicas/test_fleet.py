"""Fleet-wide competence: one lambda from every robot's records; each robot keeps its own kappa and plan."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from multicas.agent import CASAgent
from multicas.campus import Campus, load_campus
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackRecord
from multicas.fleet import FleetCompetence
from multicas.runtime import RunConfig, run


def _record(robot: str, step: int, signal: str, region: str = "b1") -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id("t", robot, 0, step),
        robot=robot,
        operator="op",
        episode=0,
        step=step,
        action="open",
        level=1,
        signal=signal,
        features={"region": region, "state": "closed", "size": "small", "mechanism": "push", "color": "red"},
    )


def _agent(campus: Campus, i: int, fleet: FleetCompetence | None) -> CASAgent:
    return CASAgent(f"robot_{i}", i, campus, profile_factory=CountsProfile, rng=np.random.default_rng(i), fleet=fleet)


def test_the_fleet_fits_each_action_and_feature_set_once_per_change_of_its_data() -> None:
    campus = load_campus("small")
    fleet = FleetCompetence(campus, CountsProfile)
    assert fleet.fitted("open", ("region", "state")) is None
    for step in range(3):
        fleet.add(_record("robot_0", step, "approve"))
    assert not fleet.add(_record("robot_0", 0, "approve"))  # idempotent by record id
    fleet.add(_record("robot_1", 10, "disapprove"))
    first = fleet.fitted("open", ("region", "state"))
    assert first is not None
    assert first.rows == 4
    assert fleet.fitted("open", ("region", "state")) is first  # unchanged data: no refit
    assert fleet.fits == 1
    other = fleet.fitted("open", ("region", "state", "size"))
    assert other is not None
    assert other.profile is not first.profile
    assert fleet.fits == 2
    codes = np.array([[0, 0]])  # b1, closed
    # 3 approvals of robot_0 and 1 refusal of robot_1 in one context
    assert first.counts.context_counts(codes)[0] == 4
    fleet.add(_record("robot_1", 11, "approve"))
    again = fleet.fitted("open", ("region", "state"))
    assert again is not None
    assert again.version != first.version
    assert again.rows == 5


def test_with_a_shared_fleet_a_robot_learns_from_answers_another_robot_received() -> None:
    campus = load_campus("small")
    fleet = FleetCompetence(campus, CountsProfile)
    alone = _agent(campus, 0, None)
    robots = [_agent(campus, i, fleet) for i in range(2)]
    for step in range(5):
        record = _record("robot_0", step, "disapprove")
        fleet.add(record)
        robots[0].log.add(record)
        alone.log.add(record)
    assert robots[1].refit()
    assert robots[0].refit()
    assert robots[1].profiles["open"] is robots[0].profiles["open"]  # one profile for the fleet
    assert not robots[1].refit()  # nothing new
    np.testing.assert_array_equal(robots[1].belief.mean, robots[0].belief.mean)
    answered = robots[1].belief.answers.max()
    assert answered == 5  # robot_1 itself received none of them
    # ... while a robot learning alone only knows its own: robot_1 of a per-robot fleet has seen nothing
    assert _agent(campus, 1, None).belief.answers.max() == 0
    alone.refit()
    np.testing.assert_allclose(alone.belief.mean, robots[1].belief.mean)
    # kappa and plans stay each robot's own
    assert robots[0].allowed_levels is not robots[1].allowed_levels


def test_competence_is_validated() -> None:
    with pytest.raises(ConfigError, match="--competence"):
        RunConfig(competence="fleet")


def test_a_shared_competence_run_fits_one_profile_per_action_for_the_fleet() -> None:
    config = RunConfig(
        campus="small", robots=3, episodes=3, seed=2, profile="counts", transport="memory", competence="shared"
    )
    result = run(config, progress=False)
    assert result.status == "complete"
    assert len(result.metrics) == 9
    per_robot = run(replace(config, competence="per-robot"), progress=False)
    # the same first episode (nothing learned yet), then each run learns from its own data
    assert [m["policy_regret"] for m in result.metrics[:3]] == [m["policy_regret"] for m in per_robot.metrics[:3]]
    assert len(result.records) > 0


def test_the_command_line_sets_the_competence_mode() -> None:
    from multicas.cli import _add_run_arguments, _run_config
    from multicas.transport.process import OneLineParser

    parser = OneLineParser(prog="multicas run")
    _add_run_arguments(parser)
    config = _run_config(parser.parse_args(["--competence", "per-robot", "--out", "x"]))
    assert config.competence == "per-robot"
    assert config.discovery == "shared"  # independent of discovery
    assert _run_config(parser.parse_args(["--out", "x"])).competence == "shared"


def test_robots_on_the_same_features_and_profiles_share_one_read_only_belief() -> None:
    campus = load_campus("small")
    fleet = FleetCompetence(campus, CountsProfile)
    for step in range(4):
        fleet.add(_record("robot_0", step, "approve" if step % 2 else "disapprove"))
    agents = [_agent(campus, i, fleet) for i in range(3)]
    for agent in agents:
        assert agent.refit()
    assert agents[0].belief is agents[1].belief is agents[2].belief
    assert agents[0].feedback is agents[2].feedback
    assert not agents[0].feedback.flags.writeable
    alone = _agent(campus, 9, None)
    alone.log.extend(fleet.log.records())
    alone.refit()
    np.testing.assert_array_equal(alone.feedback, agents[0].feedback)
    np.testing.assert_array_equal(alone.belief.upper, agents[1].belief.upper)
    fleet.add(_record("robot_1", 20, "approve"))
    assert agents[0].refit()
    assert agents[0].belief is not agents[1].belief  # robot 1 has not taken the refit yet
    assert agents[1].refit()
    assert agents[0].belief is agents[1].belief


def test_a_profile_for_new_features_starts_from_the_searched_hyperparameters_of_its_action() -> None:
    from multicas.ga2m import GA2MProfile
    from multicas.profiles import carry_hyperparameters, make_profile_factory

    campus = load_campus("small")
    factory = make_profile_factory("ga2m", 0, search=True, operator_model="mixture")
    fleet = FleetCompetence(campus, factory)
    fleet.add(_record("robot_0", 0, "approve"))
    first = fleet.fitted("open", ("region", "state"))
    assert first is not None
    base = first.profile.base  # type: ignore[attr-defined]
    assert isinstance(base, GA2MProfile)
    base.params = {"interactions": 0, "learning_rate": 0.1}  # as if its search had run
    other = fleet.fitted("open", ("region", "state", "size"))
    assert other is not None
    assert dict(other.profile.base.params) == {"interactions": 0, "learning_rate": 0.1}  # type: ignore[attr-defined]
    assert not carry_hyperparameters(CountsProfile(), CountsProfile())
