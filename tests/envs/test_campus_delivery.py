"""Semantics of campus_delivery_v0: levels and the authority, costs, infos, episodes, errors."""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable

import numpy as np
import pytest

from envs import ApproveAll, CampusDeliveryEnv, encode_action, parallel_env
from envs.campus_delivery.config import EnvConfig
from multicas.autonomy import CostModel
from multicas.campus import Campus
from multicas.errors import ConfigError, MulticasError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.types import ACTION_INDEX, AnswerStatus, CostParts, ResetInfo, StepInfo

EAST = ACTION_INDEX["east"]
OK, BUSY, TIMEOUT, ERROR = AnswerStatus.OK, AnswerStatus.BUSY, AnswerStatus.TIMEOUT, AnswerStatus.ERROR
INFO_KEYS = {
    "signal",
    "operator",
    "status",
    "action",
    "level",
    "cost",
    "features",
    "pose",
    "globals",
    "waited",
    "step",
    "at_goal",
}


class ScriptedAuthority:
    """Answers with ``answer(query)``; records every query and every reset."""

    def __init__(self, answer: Callable[[FeedbackQuery], FeedbackAnswer]) -> None:
        self.answer = answer
        self.queries: list[FeedbackQuery] = []
        self.resets = 0

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        self.queries.append(query)
        return self.answer(query)

    def reset(self) -> None:
        self.resets += 1


def answering(status: AnswerStatus, signal: str | None = None, operator: str | None = "op_a") -> ScriptedAuthority:
    """An authority that always gives the same answer."""
    answer = FeedbackAnswer(status=status, signal=signal, operator=operator)
    return ScriptedAuthority(lambda _query: answer)


def act(action: str | int, level: int = 3) -> int:
    return encode_action(action, level)


def random_legal(rng: np.random.Generator, obs: dict[str, dict[str, np.ndarray]], agents: list[str]) -> dict:
    return {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in agents}


# -- levels and the authority ------------------------------------------------------------------------------


def _at_door(door_line: Campus, authority: object, **kw: object) -> CampusDeliveryEnv:
    """One robot standing in the closed door of the door line, heading east."""
    env = parallel_env(campus=door_line, n_robots=1, tasks=[("a", "b")], authority=authority, max_cycles=50, **kw)
    env.reset(seed=0)
    env.step({"robot_0": act("east")})
    env.step({"robot_0": act("east")})
    return env


CASES = [
    # level, status, signal, happens, human cost, info signal
    (0, OK, None, True, 10.0, None),
    (1, OK, "approve", True, 2.0, "approve"),
    (1, OK, "disapprove", False, 2.0, "disapprove"),
    (2, OK, "none", True, 1.0, "none"),
    (2, OK, "override", True, 1.0 + 10.0, "override"),
    (1, TIMEOUT, None, False, 2.0, None),
    (2, ERROR, None, False, 1.0, None),
    (0, TIMEOUT, None, False, 10.0, None),
]


@pytest.mark.parametrize(("level", "status", "signal", "happens", "human", "info_signal"), CASES)
def test_level_semantics(
    door_line: Campus,
    level: int,
    status: AnswerStatus,
    signal: str | None,
    happens: bool,
    human: float,
    info_signal: str | None,
) -> None:
    authority = answering(status, signal)
    env = _at_door(door_line, authority)
    assert len(authority.queries) == 0  # the walk was at level 3
    _, rewards, _, _, infos = env.step({"robot_0": act("open", level)})
    info = infos["robot_0"]
    assert len(authority.queries) == 1
    assert env.world.door_state(0, 2) == ("open" if happens else "closed")
    assert info["signal"] == info_signal
    assert info["operator"] == "op_a"
    assert info["status"] is status
    assert info["cost"] == {"domain": 1.0, "autonomy": 0.0, "human": human}
    assert rewards["robot_0"] == -(1.0 + human)
    assert info["waited"] is False
    assert set(info) == INFO_KEYS


def test_level3_involves_no_one(door_line: Campus) -> None:
    authority = answering(OK, "approve")
    env = _at_door(door_line, authority)
    _, rewards, _, _, infos = env.step({"robot_0": act("open", 3)})
    assert authority.queries == []
    assert env.world.door_state(0, 2) == "open"
    assert infos["robot_0"]["status"] is None
    assert infos["robot_0"]["operator"] is None
    assert rewards["robot_0"] == -1.0


def test_busy_authority_makes_the_robot_wait(door_line: Campus) -> None:
    env = _at_door(door_line, answering(BUSY, operator=None))
    _, rewards, _, _, infos = env.step({"robot_0": act("open", 1)})
    assert env.world.door_state(0, 2) == "closed"
    assert infos["robot_0"]["waited"] is True
    assert infos["robot_0"]["status"] is BUSY
    assert infos["robot_0"]["cost"] == {"domain": 1.0, "autonomy": 0.0, "human": 0.0}
    assert rewards["robot_0"] == -1.0


@pytest.mark.parametrize(("signal", "level"), [("override", 1), ("approve", 2), ("maybe", 1), (None, 2)])
def test_signal_impossible_at_the_level_is_an_error(
    door_line: Campus, caplog: pytest.LogCaptureFixture, signal: str | None, level: int
) -> None:
    env = _at_door(door_line, answering(OK, signal))
    _, rewards, _, _, infos = env.step({"robot_0": act("open", level)})
    assert infos["robot_0"]["status"] is ERROR
    assert infos["robot_0"]["signal"] is None
    assert env.world.door_state(0, 2) == "closed"
    assert rewards["robot_0"] == -(1.0 + {1: 2.0, 2: 1.0}[level])  # no approval, at the level's full cost
    assert f"authority gave signal {signal!r} at level {level} for robot_0; treated as an error" in caplog.text


def test_autonomy_and_override_costs_from_the_cost_model(door_line: Campus) -> None:
    costs = CostModel(human_cost=(5.0, 3.0, 2.0, 0.0), override_cost=4.0, autonomy_cost=(0.5, 0.25, 0.125, 1.0))
    env = _at_door(door_line, answering(OK, "override"), costs=costs)
    _, rewards, _, _, infos = env.step({"robot_0": act("open", 2)})
    assert infos["robot_0"]["cost"] == {"domain": 1.0, "autonomy": 0.125, "human": 6.0}
    assert rewards["robot_0"] == -7.125
    _, rewards, _, _, infos = env.step({"robot_0": act("east", 3)})
    assert rewards["robot_0"] == -2.0


def test_query_carries_the_complete_situation(door_line: Campus) -> None:
    authority = answering(OK, None)
    env = parallel_env(campus=door_line, n_robots=1, tasks=[("a", "b")], authority=authority, run="run_7")
    env.reset(seed=0, options={"episode": 12})
    env.step({"robot_0": act("east", 0)})
    env.step({"robot_0": act("east", 3)})
    _, _, _, _, infos = env.step({"robot_0": act("open", 0)})
    first, second = authority.queries
    tod = infos["robot_0"]["globals"]["time_of_day"]
    assert (first.run, first.robot, first.robot_index, first.episode, first.step, first.action, first.level) == (
        "run_7",
        "robot_0",
        0,
        12,
        0,
        "east",
        0,
    )
    assert first.features == {"time_of_day": tod}  # plain cell: only the globals
    assert (second.step, second.action) == (2, "open")
    assert second.features == {"region": "b1", "size": "small", "state": "closed", "time_of_day": tod}
    assert infos["robot_0"]["features"] == second.features
    assert infos["robot_0"]["pose"] == (0, 2, EAST, "open")


def test_authority_called_exactly_when_a_human_is_needed(tiny8_campus: Campus) -> None:
    authority = ScriptedAuthority(
        lambda q: FeedbackAnswer(status=OK, signal={0: None, 1: "approve", 2: "none"}[q.level], operator="op")
    )
    env = parallel_env(campus=tiny8_campus, n_robots=4, authority=authority, max_cycles=60)
    rng = np.random.default_rng(0)
    expected = []
    obs, _ = env.reset(seed=1)
    assert authority.resets == 1
    for _ in range(5):
        while env.agents:
            actions = random_legal(rng, obs, env.agents)
            expected += [(a, env.steps) for a, v in actions.items() if v % 4 < 3]
            obs, _, _, _, infos = env.step(actions)
            for agent, info in infos.items():
                assert (info["status"] is None) == (actions[agent] % 4 == 3)
        obs, _ = env.reset()
    assert [(q.robot, q.step) for q in authority.queries] == expected
    assert len(expected) > 300
    assert authority.resets == 6


def test_default_authority_approves_everything() -> None:
    env = parallel_env(campus="reference", n_robots=2)
    assert isinstance(env.authority, ApproveAll)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({"robot_0": act("wait", 1), "robot_1": act("wait", 2)})
    assert (infos["robot_0"]["signal"], infos["robot_0"]["operator"]) == ("approve", "auto")
    assert infos["robot_1"]["signal"] == "none"
    assert infos["robot_1"]["status"] is OK
    assert env.authority.calls == 2
    # The status is an AnswerStatus member, and a StrEnum: it still reads and serialises as the string.
    assert infos["robot_1"]["status"] == "ok"
    assert json.dumps({"status": infos["robot_1"]["status"]}) == '{"status": "ok"}'


def test_infos_are_the_typed_dicts(tiny8_campus: Campus) -> None:
    """Every reset and step info has exactly the keys of ResetInfo / StepInfo, filled with real values."""
    assert StepInfo.__required_keys__ == INFO_KEYS
    statuses = itertools.cycle([OK, OK, BUSY, TIMEOUT, ERROR])
    authority = ScriptedAuthority(
        lambda q: FeedbackAnswer(status=next(statuses), signal={0: None, 1: "approve", 2: "override"}[q.level])
    )
    env = parallel_env(campus=tiny8_campus, n_robots=4, max_cycles=40, authority=authority)
    rng = np.random.default_rng(2)
    obs, infos = env.reset(seed=2)
    seen_statuses: set[AnswerStatus | None] = set()
    for info in infos.values():
        assert set(info) == ResetInfo.__required_keys__
        assert [type(x) for x in info["pose"]] == [int, int, int, str]
    while env.agents:
        obs, _, _, _, infos = env.step(random_legal(rng, obs, env.agents))
        for info in infos.values():
            assert set(info) == StepInfo.__required_keys__
            assert [type(x) for x in info["pose"]] == [int, int, int, str]
            assert set(info["cost"]) == CostParts.__required_keys__
            assert all(isinstance(v, float) for v in info["cost"].values())
            assert info["status"] is None or isinstance(info["status"], AnswerStatus)
            seen_statuses.add(info["status"])
    assert seen_statuses == {None, OK, BUSY, TIMEOUT, ERROR}


# -- episodes: termination, truncation, tasks, seeding ------------------------------------------------------


def test_termination_at_goal_and_agents_leave(door_line: Campus) -> None:
    env = parallel_env(campus=door_line, n_robots=2, tasks=[("a", "b"), ("b", "a")], max_cycles=40)
    env.reset(seed=0)
    plan = ["east", "east", "open", "east", "east"]
    for a in plan[:-1]:
        env.step({"robot_0": act(a), "robot_1": act("wait")})
    obs, rewards, terms, truncs, infos = env.step({"robot_0": act("east"), "robot_1": act("wait")})
    assert terms == {"robot_0": True, "robot_1": False}
    assert truncs == {"robot_0": False, "robot_1": False}
    assert infos["robot_0"]["at_goal"]
    assert set(obs) == set(rewards) == {"robot_0", "robot_1"}
    assert env.agents == ["robot_1"]
    with pytest.raises(ConfigError, match="not live"):
        env.step({"robot_0": act("wait"), "robot_1": act("wait")})
    obs, *_ = env.step({"robot_1": act("wait")})
    assert set(obs) == {"robot_1"}


def test_truncation_at_max_cycles(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=2, max_cycles=3)
    env.reset(seed=0)
    for t in range(3):
        _, _, terms, truncs, _ = env.step({a: act("wait") for a in env.agents})
        assert all(truncs.values()) == (t == 2)
        assert not any(terms.values())
    assert env.agents == []
    assert env.step({}) == ({}, {}, {}, {}, {})


def test_max_cycles_has_one_source(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=2, max_cycles=50)
    assert env.max_cycles == 50
    assert "max_cycles" not in {f.name for f in dataclasses.fields(EnvConfig)}
    env.max_cycles = 3  # what PettingZoo's parallel_api_test does
    env.reset(seed=0)
    for t in range(3):
        _, _, _, truncs, _ = env.step({a: act("wait") for a in env.agents})
        assert all(truncs.values()) == (t == 2)
    assert env.agents == []
    for bad in (0, -1, 2.5, True, "9", None):
        with pytest.raises(ConfigError, match="max_cycles must be"):
            env.max_cycles = bad
    assert env.max_cycles == 3
    env.max_cycles = np.int64(7)
    assert env.max_cycles == 7
    assert type(env.max_cycles) is int


def test_random_tasks_and_reset_infos(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=8)
    offices = set(tiny8_campus.offices.values())
    for seed in range(10):
        _, infos = env.reset(seed=seed)
        starts = [info["start"] for info in infos.values()]
        assert len(set(starts)) == 8
        assert set(starts) <= offices
        for info in infos.values():
            assert info["goal"] in offices
            assert info["goal"] != info["start"]
            assert info["pose"] == (*info["start"], -1, "")
            assert set(info) == {"pose", "globals", "start", "goal", "episode"}


def test_fixed_tasks_and_per_episode_override(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=2, tasks=[("a", "h"), ("c", "f")])
    _, infos = env.reset(seed=0)
    assert (infos["robot_0"]["start"], infos["robot_0"]["goal"]) == ((0, 0), (5, 6))
    _, infos = env.reset(options={"tasks": [("b", "d"), ("e", "g")]})
    assert (infos["robot_1"]["start"], infos["robot_1"]["goal"]) == ((2, 6), (4, 6))
    _, infos = env.reset()
    assert infos["robot_1"]["start"] == (0, 6)


def test_episode_counter() -> None:
    env = parallel_env(campus="reference", n_robots=1)
    episodes = [env.reset()[1]["robot_0"]["episode"] for _ in range(3)]
    assert episodes == [0, 1, 2]
    assert env.reset(options={"episode": 40})[1]["robot_0"]["episode"] == 40
    assert env.reset()[1]["robot_0"]["episode"] == 41


# -- errors ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"campus": "atlantis"}, "no such campus"),
        ({"campus": "reference", "n_robots": 0}, "n_robots must be >= 1"),
        ({"campus": "reference", "n_robots": 22}, "only 21 offices"),
        ({"campus": "reference", "n_robots": 1, "tasks": [("a", "zz")]}, "unknown office 'zz'"),
        ({"campus": "reference", "n_robots": 2, "tasks": [("a", "b")]}, "1 tasks given for 2 robots"),
        ({"campus": "reference", "n_robots": 1, "tasks": [("a", "a")]}, "start and goal"),
        ({"campus": "reference", "n_robots": 1, "tasks": "ab"}, "list of"),
        ({"campus": "reference", "max_cycles": 0}, "max_cycles"),
        ({"campus": "reference", "door_hold_steps": -1}, "door_hold_steps"),
        ({"campus": "reference", "render_mode": "vr"}, "render_mode"),
        ({"campus": "reference", "authority": object()}, "authority"),
        ({"campus": 42}, "campus must be"),
        ({"campus": "reference", "n_robots": 2.5}, "integer"),
    ],
)
def test_bad_arguments(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parallel_env(**kwargs)


def test_bad_steps_and_resets(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=2)
    with pytest.raises(MulticasError, match="reset"):
        env.step({"robot_0": 0, "robot_1": 0})
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="no action for live agent 'robot_1'"):
        env.step({"robot_0": 27})
    with pytest.raises(ConfigError, match=r"0\.\.27"):
        env.step({"robot_0": 28, "robot_1": 0})
    with pytest.raises(ConfigError, match="integer"):
        env.step({"robot_0": 1.0, "robot_1": 0})
    with pytest.raises(ConfigError, match="not live"):
        env.step({"robot_0": 27, "robot_1": 27, "robot_9": 27})
    assert env.steps == 0  # nothing moved
    with pytest.raises(ConfigError, match="episode"):
        env.reset(options={"episode": -1})
    with pytest.raises(ConfigError, match="unknown office"):
        env.reset(options={"tasks": [("a", "q"), ("b", "c")]})
    obs, infos = env.reset(options={"unrelated": 1})
    assert set(obs) == set(infos) == {"robot_0", "robot_1"}


def test_accepts_numpy_actions(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=1)
    env.reset(seed=0)
    _, rewards, *_ = env.step({"robot_0": np.int32(27)})
    assert rewards["robot_0"] == -1.0
