"""Tests of multicas.runtime.config: every choice of a run is validated, bad ones are one clear error."""

from __future__ import annotations

import pytest

from multicas.errors import ConfigError
from multicas.runtime import RunConfig, run
from multicas.runtime.robots import agent_settings


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"robots": 0}, "--robots"),
        ({"episodes": 0}, "--episodes"),
        ({"discovery": "sometimes"}, "--discovery"),
        ({"task": "ab"}, "--task"),
        ({"operator_model": "crowd"}, "--operator-model must be one of"),
        ({"ga2m_search": "yes"}, "--ga2m-search must be true or false"),
    ],
    ids=["robots=0", "episodes=0", "discovery=sometimes", "task=ab", "operator_model=crowd", "ga2m_search=yes"],
)
def test_bad_run_config_is_a_clear_error(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig(**kwargs)


def test_unknown_task_office_is_a_clear_error():
    with pytest.raises(ConfigError, match="no office 'z'"):
        run(RunConfig(campus="small", task="a:z", transport="memory", episodes=1), progress=False)


def test_discovery_on_is_the_shared_service():
    assert RunConfig(discovery="on").discovery == "shared"


def test_an_answer_teaches_the_fleet_that_shares_competence_and_only_the_robot_otherwise():
    assert agent_settings(RunConfig(robots=8, competence="shared")).explore.shared_by == 8
    assert agent_settings(RunConfig(robots=8, competence="per-robot")).explore.shared_by == 1
    baseline = RunConfig(robots=8, competence="shared", learner="level0", discovery="off")
    assert agent_settings(baseline).explore.shared_by == 1


@pytest.mark.parametrize("competence", ["shared", "per-robot"])
@pytest.mark.parametrize("search", [False, True])
def test_the_ga2m_search_reaches_every_profile_of_the_run(search, competence):
    from multicas.campus import load_campus
    from multicas.runtime.robots import build_local
    from operators.pool import load_pool

    cfg = RunConfig(robots=2, ga2m_search=search, competence=competence, transport="memory")
    campus = load_campus(cfg.campus)
    local = build_local(cfg, campus, load_pool(cfg.pool, campus), "r", ["robot_0", "robot_1"])
    factories = [agent.profile_factory for agent in local.agents.values()]
    fleets = {id(agent.fleet): agent.fleet for agent in local.agents.values() if agent.fleet is not None}
    factories += [fleet.profile_factory for fleet in fleets.values()]
    assert len(fleets) == (competence == "shared")
    for factory in factories:
        profile = factory()
        base = getattr(profile, "base", profile)  # the operator model wraps the pooled GA2M
        assert base.settings.search is search
