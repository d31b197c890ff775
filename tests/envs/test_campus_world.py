"""The shared world of campus_delivery_v0: actions and spaces, movement, congestion, doors, traffic, globals."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from envs import ApproveAll, decode_action, encode_action, parallel_env
from envs.campus_delivery.observations import FEATURE_OFFSET
from multicas.campus import Campus, load_campus
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.types import ACTION_INDEX, ACTIONS

EAST, WAIT = ACTION_INDEX["east"], ACTION_INDEX["wait"]


def act(action: str | int, level: int = 3) -> int:
    return encode_action(action, level)


class RecordingApproveAll(ApproveAll):
    """:class:`ApproveAll` that keeps the queries it answered."""

    def __init__(self) -> None:
        super().__init__()
        self.queries: list[FeedbackQuery] = []

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        self.queries.append(query)
        return super().request(query)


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
    authority = RecordingApproveAll()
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
