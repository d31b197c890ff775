"""Semantics of campus_delivery_v0: actions, levels and the authority, costs, shared world, errors."""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import data_equivalence

from envs import ApproveAll, CampusDeliveryEnv, campus_delivery_v0, decode_action, encode_action, parallel_env
from envs.campus_delivery.config import EnvConfig
from envs.campus_delivery.env import FEATURE_OFFSET
from multicas.autonomy import CostModel
from multicas.campus import Campus, load_campus
from multicas.domain import build_domain
from multicas.errors import ConfigError, MulticasError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.types import ACTION_INDEX, ACTIONS, AnswerStatus, CostParts, ResetInfo, StepInfo

NORTH, EAST, SOUTH, WEST = 0, 1, 2, 3
OPEN, CROSS, WAIT = ACTION_INDEX["open"], ACTION_INDEX["cross"], ACTION_INDEX["wait"]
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


# -- actions and spaces --------------------------------------------------------------------------------


def test_encode_decode_round_trip() -> None:
    pairs = [decode_action(encode_action(a, lv)) for a, lv in itertools.product(range(7), range(4))]
    assert pairs == list(itertools.product(range(7), range(4)))
    assert encode_action("cross", 2) == 5 * 4 + 2
    assert decode_action(np.int64(27)) == (6, 3)
    for bad in (
        lambda: encode_action("fly", 0),
        lambda: encode_action(7, 0),
        lambda: encode_action(0, 4),
        lambda: decode_action(28),
        lambda: decode_action(-1),
        lambda: decode_action(1.5),
    ):
        with pytest.raises(ConfigError):
            bad()


def test_spaces_are_stable_and_observations_fit(tiny8_path: Path) -> None:
    env = parallel_env(campus=tiny8_path, n_robots=3)
    obs, _ = env.reset(seed=0)
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.action_space(agent).n == 28
        assert env.observation_space(agent).contains(obs[agent])
        assert obs[agent]["action_mask"].dtype == np.int8
    assert env.observation_space("robot_0") is not env.observation_space("robot_1")


def test_observation_vector(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=1, tasks=[("d", "e")])
    obs, infos = env.reset(seed=3)
    columns = env.feature_columns
    assert columns[:4] == (("door", "region"), ("door", "size"), ("door", "mechanism"), ("door", "state"))
    assert columns[-1] == ("global", "time_of_day")
    vec = obs["robot_0"]["observation"]
    tod = infos["robot_0"]["globals"]["time_of_day"]
    # d is (2, 0), e is (2, 6); plain cell: no heading, only the global feature is sensed.
    assert list(vec[:5]) == [2, 0, 0, 2, 6]
    assert list(vec[FEATURE_OFFSET:-1]) == [0] * (len(columns) - 1)
    assert vec[-1] == ["morning", "afternoon"].index(tod) + 1
    # Walk east onto the crosswalk at (2, 2): heading east, crosswalk features filled in.
    env.step({"robot_0": act("east")})
    obs, _, _, _, infos = env.step({"robot_0": act("east")})
    vec = obs["robot_0"]["observation"]
    row, col, heading, traffic = infos["robot_0"]["pose"]
    assert (row, col, heading) == (2, 2, EAST)
    assert list(vec[:5]) == [2, 2, EAST + 1, 2, 6]
    values = dict(zip(columns, vec[FEATURE_OFFSET:], strict=True))
    assert values[("crosswalk", "region")] == 1  # r1
    assert values[("crosswalk", "visibility")] == 1  # low
    assert values[("crosswalk", "traffic")] == ["empty", "light", "busy"].index(traffic) + 1
    assert values[("door", "region")] == 0
    assert values[("door", "state")] == 0


def test_action_mask_follows_the_physics(door_line: Campus, crosswalk_line: Campus) -> None:
    env = parallel_env(campus=door_line, n_robots=1, tasks=[("a", "b")])
    obs, _ = env.reset(seed=0)
    legal = {decode_action(int(k)) for k in np.flatnonzero(obs["robot_0"]["action_mask"])}
    assert legal == {(a, lv) for a in (EAST, WAIT) for lv in range(4)}  # a is the west end of one row
    env.step({"robot_0": act("east")})
    obs, *_ = env.step({"robot_0": act("east")})  # into the closed door, heading east
    mask = obs["robot_0"]["action_mask"]
    assert mask[act("open", 0)] == 1
    assert mask[act("east", 1)] == 0  # blocked until open
    assert mask[act("west", 2)] == 1
    assert mask[act("cross", 3)] == 0
    obs, *_ = env.step({"robot_0": act("open")})
    mask = obs["robot_0"]["action_mask"]
    assert mask[act("open", 3)] == 0
    assert mask[act("east", 3)] == 1
    assert not mask.flags.writeable

    env = parallel_env(campus=crosswalk_line, n_robots=1, tasks=[("a", "b")])
    env.reset(seed=0)
    env.step({"robot_0": act("east")})
    obs, *_ = env.step({"robot_0": act("east")})
    mask = obs["robot_0"]["action_mask"]
    assert mask[act("cross", 1)] == 1
    assert mask[act("east", 3)] == 0
    assert mask[act("west", 3)] == 1


# -- movement agrees with the robot model ----------------------------------------------------------------


def test_single_robot_moves_like_the_domain_model() -> None:
    """Every world transition of a lone robot is in the support of T of multicas.domain (row, col, heading)."""
    campus = load_campus("reference")
    domain = build_domain(campus)
    env = parallel_env(campus=campus, n_robots=1, max_cycles=100_000)
    obs, infos = env.reset(seed=5)
    rng = np.random.default_rng(1)
    pose = infos["robot_0"]["pose"]
    globals_ = infos["robot_0"]["globals"]
    checked = 0
    moved_through_doors = 0
    while checked < 3000:
        if not env.agents:
            obs, infos = env.reset()
            pose, globals_ = infos["robot_0"]["pose"], infos["robot_0"]["globals"]
        # Mostly legal actions, sometimes any action, all at level 3.
        a = (
            int(rng.integers(7))
            if rng.random() < 0.2
            else decode_action(int(rng.choice(np.flatnonzero(obs["robot_0"]["action_mask"]))))[0]
        )
        state = domain.state_at(*pose, globals_)
        row = domain.transitions[state * 7 + a]
        support = {domain.states[int(j)][1:4] for j in row.indices[row.data > 0]}
        obs, _, _, _, infos = env.step({"robot_0": act(a)})
        new_pose = infos["robot_0"]["pose"]
        assert tuple(new_pose[:3]) in support, (pose, ACTIONS[a], new_pose, support)
        if campus.grid[pose[0]][pose[1]] == "D" and new_pose[:2] != pose[:2]:
            moved_through_doors += 1
        pose = new_pose
        checked += 1
    assert moved_through_doors > 0


# -- shared world: congestion, doors, traffic -----------------------------------------------------------


def test_congestion_one_robot_per_door_cell(door_line: Campus) -> None:
    env = parallel_env(campus=door_line, n_robots=2, tasks=[("a", "b"), ("a", "b")])
    env.reset(seed=0)
    east = {"robot_0": act("east"), "robot_1": act("east")}
    _, _, _, _, infos = env.step(east)
    assert infos["robot_0"]["pose"][:2] == infos["robot_1"]["pose"][:2] == (0, 1)  # free cells hold both
    _, _, _, _, infos = env.step(east)
    assert infos["robot_0"]["pose"][:2] == (0, 2)  # robot_0 acts first and takes the door cell
    assert infos["robot_1"]["pose"][:2] == (0, 1)  # robot_1 waits
    env.step({"robot_0": act("open"), "robot_1": act("east")})
    _, _, _, _, infos = env.step(east)  # robot_0 leaves first, so robot_1 may enter in the same step
    assert infos["robot_0"]["pose"][:2] == (0, 3)
    assert infos["robot_1"]["pose"] == (0, 2, EAST, "open")


def test_congestion_order_matters(door_line: Campus) -> None:
    """The robot ahead is robot_1: robot_0 (acting first) finds the door occupied that step."""
    env = parallel_env(campus=door_line, n_robots=2, tasks=[("a", "b"), ("a", "b")])
    env.reset(seed=0)
    env.step({"robot_0": act("wait"), "robot_1": act("east")})
    env.step({"robot_0": act("east"), "robot_1": act("east")})  # robot_1 in the door, robot_0 at (0, 1)
    env.step({"robot_0": act("wait"), "robot_1": act("open")})
    _, _, _, _, infos = env.step({"robot_0": act("east"), "robot_1": act("east")})
    assert infos["robot_0"]["pose"][:2] == (0, 1)
    assert infos["robot_1"]["pose"][:2] == (0, 3)
    _, _, _, _, infos = env.step({"robot_0": act("east"), "robot_1": act("wait")})
    assert infos["robot_0"]["pose"] == (0, 2, EAST, "open")


def test_offices_hold_many_robots(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=3, tasks=[("a", "h"), ("a", "g"), ("a", "f")])
    _, infos = env.reset(seed=0)
    assert {info["pose"] for info in infos.values()} == {(0, 0, -1, "")}


@pytest.mark.parametrize("hold", [0, 1, 2, 4])
def test_door_hold_time(door_line: Campus, hold: int) -> None:
    env = parallel_env(campus=door_line, n_robots=1, tasks=[("a", "b")], door_hold_steps=hold, max_cycles=50)
    env.reset(seed=0)
    env.step({"robot_0": act("east")})
    env.step({"robot_0": act("east")})
    assert env.world.door_state(0, 2) == "closed"
    env.step({"robot_0": act("open")})
    assert env.world.door_state(0, 2) == "open"
    for _ in range(hold + 5):  # the opener stays in the doorway: the door stays open
        env.step({"robot_0": act("wait")})
        assert env.world.door_state(0, 2) == "open"
    trace = []
    env.step({"robot_0": act("east")})  # step L: the robot leaves the door cell
    trace.append(env.world.door_state(0, 2))
    for _ in range(hold + 1):
        env.step({"robot_0": act("wait")})
        trace.append(env.world.door_state(0, 2))
    # Open during the `hold` steps after L (anyone acting then finds it open), closed at the end of L + hold.
    assert trace == ["open"] * hold + ["closed"] * 2


def test_door_hold_defaults_to_the_campus(door_line: Campus) -> None:
    assert door_line.door_hold_steps == 3
    assert parallel_env(campus=door_line, n_robots=1).world.door_hold_steps == 3
    assert parallel_env(campus=door_line, n_robots=1, door_hold_steps=7).world.door_hold_steps == 7


def test_shared_open_door_is_seen_open(door_line: Campus) -> None:
    env = parallel_env(campus=door_line, n_robots=2, tasks=[("a", "b"), ("a", "b")], door_hold_steps=3)
    env.reset(seed=0)
    env.step({"robot_0": act("east"), "robot_1": act("wait")})
    env.step({"robot_0": act("east"), "robot_1": act("east")})
    env.step({"robot_0": act("open"), "robot_1": act("wait")})
    _, _, _, _, infos = env.step({"robot_0": act("east"), "robot_1": act("east")})
    assert infos["robot_1"]["pose"] == (0, 2, EAST, "open")
    _, _, _, _, infos = env.step({"robot_0": act("east"), "robot_1": act("east")})  # no open needed
    assert infos["robot_1"]["pose"][:2] == (0, 3)
    assert infos["robot_0"]["at_goal"]


def test_traffic_moves_every_step_and_is_shared(crosswalk_line: Campus) -> None:
    """Cycling traffic (empty -> light -> busy): it moves whether or not anyone is there."""
    values = ["empty", "light", "busy"]
    env = parallel_env(campus=crosswalk_line, n_robots=2, tasks=[("a", "b"), ("a", "b")], max_cycles=50)
    env.reset(seed=0)
    assert env.world.traffic_at(0, 2) == "empty"
    seen = []
    for t in range(6):
        _, _, _, _, infos = env.step({"robot_0": act("wait"), "robot_1": act("wait")})
        seen.append(env.world.traffic_at(0, 2))
        assert infos["robot_0"]["step"] == t
    assert seen == [values[(t + 1) % 3] for t in range(6)]
    env.step({"robot_0": act("east"), "robot_1": act("east")})
    obs, _, _, _, infos = env.step({"robot_0": act("east"), "robot_1": act("east")})  # robot_0 on the crosswalk
    current = env.world.traffic_at(0, 2)
    assert infos["robot_0"]["pose"] == (0, 2, EAST, current)
    assert obs["robot_0"]["observation"][-2] == values.index(current) + 1  # the traffic column
    authority = answering(OK, "approve")
    env.authority = authority
    _, _, _, _, infos = env.step({"robot_0": act("cross", 1), "robot_1": act("east", 1)})
    # Both queries in one step see the same process value; robot_0 crossed, so robot_1 got in.
    assert authority.queries[0].features["traffic"] == current
    assert infos["robot_0"]["pose"][:2] == (0, 3)
    assert infos["robot_1"]["pose"] == (0, 2, EAST, env.world.traffic_at(0, 2))
    assert infos["robot_1"]["features"] == {"time_of_day": infos["robot_1"]["globals"]["time_of_day"]}


def test_crosswalks_have_independent_processes(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=1)
    env.reset(seed=0)
    pairs = set()
    for _ in range(60):
        env.step({a: act("wait") for a in env.agents})
        pairs.add((env.world.traffic_at(2, 2), env.world.traffic_at(3, 3)))
    assert len(pairs) > 3  # not in lockstep
    assert any(x != y for x, y in pairs)


def test_globals_drawn_once_per_episode_for_everyone(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=4, max_cycles=5)
    seen = set()
    for episode in range(30):
        _, infos = env.reset(seed=episode)
        values = {info["globals"]["time_of_day"] for info in infos.values()}
        assert len(values) == 1
        for _ in range(3):
            _, _, _, _, step_infos = env.step({a: act("wait") for a in env.agents})
            assert {i["globals"]["time_of_day"] for i in step_infos.values()} == values
        seen |= values
    assert seen == {"morning", "afternoon"}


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


def _rollout(env: CampusDeliveryEnv, seed: int, steps: int, *, reseed: bool = True) -> list:
    """``steps`` steps of random legal actions drawn from ``seed``; the first reset is seeded unless not ``reseed``."""
    rng = np.random.default_rng(seed + 1000)
    obs, infos = env.reset(seed=seed if reseed else None)
    trace: list = [(obs, infos)]
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            trace.append((obs, infos))
        out = env.step(random_legal(rng, obs, env.agents))
        obs = out[0]
        trace.append(out)
    return trace


def test_determinism_over_500_steps(tiny8_campus: Campus) -> None:
    """Two envs with one seed agree exactly for 500 steps (PettingZoo 1.27's parallel_seed_test checks one)."""

    def make() -> CampusDeliveryEnv:
        authority = ScriptedAuthority(
            lambda q: FeedbackAnswer(
                status=OK,
                signal={0: None, 1: "disapprove" if q.step % 3 else "approve", 2: "none"}[q.level],
                operator="op",
            )
        )
        return parallel_env(campus=tiny8_campus, n_robots=3, max_cycles=120, authority=authority)

    first, second = _rollout(make(), 7, 500), _rollout(make(), 7, 500)
    assert len(first) == len(second) > 500
    for a, b in zip(first, second, strict=True):
        assert data_equivalence(a, b, exact=True)
    other = _rollout(make(), 8, 500)
    assert not all(data_equivalence(a, b, exact=True) for a, b in zip(first, other, strict=False))


def test_reset_without_seed_continues_the_stream(tiny8_campus: Campus) -> None:
    a, b = parallel_env(campus=tiny8_campus, n_robots=3), parallel_env(campus=tiny8_campus, n_robots=3)
    a.reset(seed=3)
    b.reset(seed=3)
    assert data_equivalence(a.reset(), b.reset(), exact=True)
    reseeded = parallel_env(campus=tiny8_campus, n_robots=3)

    def tasks(infos: dict) -> tuple:
        return tuple((i["start"], i["goal"], i["globals"]["time_of_day"]) for i in infos.values())

    firsts = {tasks(reseeded.reset(seed=3)[1]) for _ in range(3)}
    continued = {tasks(a.reset()[1]) for _ in range(6)}
    assert len(firsts) == 1
    assert len(continued) > 1


@pytest.mark.parametrize("seed", [0, 3, 42, 2**31 - 1, 2**40 + 5])
def test_gymnasium_seeding_gives_numpys_default_stream(tiny8_campus: Campus, seed: int) -> None:
    """reset(seed=n) seeds with gymnasium.utils.seeding.np_random(n): the stream of np.random.default_rng(n)."""
    generator, entropy = seeding.np_random(seed)
    reference = np.random.default_rng(seed)
    assert entropy == seed
    assert generator.bit_generator.state == reference.bit_generator.state
    assert np.array_equal(generator.permutation(8), reference.permutation(8))
    assert np.array_equal(generator.integers(7, size=20), reference.integers(7, size=20))
    assert np.array_equal(generator.random(50), reference.random(50))
    # End to end: an env seeded through Gymnasium runs exactly like one handed default_rng(seed).
    seeded = parallel_env(campus=tiny8_campus, n_robots=3, max_cycles=40)
    handed = parallel_env(campus=tiny8_campus, n_robots=3, max_cycles=40)
    handed.np_random = np.random.default_rng(seed)
    first = _rollout(seeded, seed, 150)
    second = _rollout(handed, seed, 150, reseed=False)
    assert all(data_equivalence(a, b, exact=True) for a, b in zip(first, second, strict=True))
    assert seeded.np_random_seed == seed
    assert handed.np_random_seed == -1  # assigned directly, as in Gymnasium


def test_np_random_as_in_gymnasium(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=2)
    assert isinstance(env.np_random, np.random.Generator)  # first use: seeded from entropy
    assert env.np_random_seed >= 0
    _, infos = env.reset()  # no seed: the stream already there is used
    replay = parallel_env(campus=tiny8_campus, n_robots=2)
    assert replay.reset(seed=env.np_random_seed)[1] == infos
    fresh_a, fresh_b = parallel_env(campus=tiny8_campus, n_robots=2), parallel_env(campus=tiny8_campus, n_robots=2)
    fresh_a.reset()
    fresh_b.reset()
    assert fresh_a.np_random_seed != fresh_b.np_random_seed  # a first reset without seed draws entropy
    env.reset(seed=np.int64(5))
    assert env.np_random_seed == 5
    before = env.np_random
    env.reset()
    assert env.np_random is before
    assert env.np_random_seed == 5
    aec = campus_delivery_v0.env(campus=tiny8_campus, n_robots=2)
    aec.reset(seed=11)
    assert aec.unwrapped.np_random_seed == 11


@pytest.mark.parametrize("seed", [-1, 1.5, "7"])
def test_bad_seeds(tiny8_campus: Campus, seed: object) -> None:
    with pytest.raises(ConfigError, match="seed must be an integer >= 0"):
        parallel_env(campus=tiny8_campus, n_robots=1).reset(seed=seed)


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
