"""PettingZoo's own conformance tests on campus_delivery_v0: 1, 3 and 8 robots on three campuses."""

from __future__ import annotations

import functools
import re
import types
from collections import deque
from pathlib import Path

import pettingzoo
import pettingzoo.test as pzt
import pytest
from pettingzoo.utils import aec_to_parallel
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import BaseWrapper, OrderEnforcingWrapper

import envs
from envs import campus_delivery_v0
from multicas.campus import Campus, load_campus

# api_test's advice for envs it does not whitelist by name: we deliberately use a Dict observation
# (observation + action_mask, the classic-env convention).
pytestmark = [
    pytest.mark.filterwarnings("ignore:Observation is not a NumPy array:UserWarning"),
    pytest.mark.filterwarnings("ignore:Observation space for each agent probably should be:UserWarning"),
]

CAMPUSES = ("tiny8", "small", "reference")
ROBOTS = (1, 3, 8)


@pytest.fixture(params=CAMPUSES)
def campus(request: pytest.FixtureRequest, tiny8_path: Path) -> str | Path:
    """The campus argument: the tiny fixture file or a built-in name."""
    return tiny8_path if request.param == "tiny8" else request.param


def far_tasks(campus: Campus, n: int) -> list[tuple[str, str]]:
    """For each of the first ``n`` offices, a task to the office farthest from it (grid distance)."""
    tasks = []
    for letter, start in list(campus.offices.items())[:n]:
        dist = {start: 0}
        queue = deque([start])
        while queue:
            r, c = queue.popleft()
            for dr, dc in ((-1, 0), (0, 1), (1, 0), (0, -1)):
                nxt = (r + dr, c + dc)
                if campus.token(*nxt) != "X" and nxt not in dist:
                    dist[nxt] = dist[(r, c)] + 1
                    queue.append(nxt)
        goal = max((g for g in campus.offices if g != letter), key=lambda g: dist.get(campus.offices[g], -1))
        assert dist[campus.offices[goal]] > 4
        tasks.append((letter, goal))
    return tasks


@pytest.mark.parametrize("n_robots", ROBOTS)
def test_aec_api(campus: str | Path, n_robots: int) -> None:
    env = campus_delivery_v0.env(campus=campus, n_robots=n_robots, max_cycles=150)
    pzt.api_test(env, num_cycles=300)
    assert env.possible_agents == [f"robot_{i}" for i in range(n_robots)]


@pytest.mark.parametrize("n_robots", ROBOTS)
def test_parallel_api(campus: str | Path, n_robots: int) -> None:
    env = campus_delivery_v0.parallel_env(campus=campus, n_robots=n_robots)
    pzt.parallel_api_test(env, num_cycles=300)
    assert env.max_cycles == 300  # parallel_api_test sets it; the env honours it
    assert not env.agents or env.steps <= 300


@pytest.mark.parametrize("n_robots", ROBOTS)
def test_seed(campus: str | Path, n_robots: int) -> None:
    pzt.seed_test(functools.partial(campus_delivery_v0.env, campus=campus, n_robots=n_robots), num_cycles=200)
    pzt.parallel_seed_test(functools.partial(campus_delivery_v0.parallel_env, campus=campus, n_robots=n_robots))
    first = campus_delivery_v0.parallel_env(campus=campus, n_robots=n_robots)
    second = campus_delivery_v0.parallel_env(campus=campus, n_robots=n_robots)
    assert first.reset(seed=42)[1] == second.reset(seed=42)[1]


@pytest.mark.parametrize("n_robots", ROBOTS)
def test_max_cycles(campus: str | Path, n_robots: int) -> None:
    # Far tasks: no robot can reach its goal within the 4 steps the test runs (it does not seed).
    tasks = far_tasks(load_campus(campus), n_robots)
    module = types.SimpleNamespace(
        env=functools.partial(campus_delivery_v0.env, campus=campus, n_robots=n_robots, tasks=tasks),
        parallel_env=functools.partial(campus_delivery_v0.parallel_env, campus=campus, n_robots=n_robots, tasks=tasks),
    )
    pzt.max_cycles_test(module)
    par = module.parallel_env(max_cycles=4)
    par.reset(seed=0)
    for _ in range(4):
        _, _, _, truncations, _ = par.step({a: 6 * 4 + 3 for a in par.agents})
    assert all(truncations.values())
    assert par.agents == []


@pytest.mark.parametrize("n_robots", ROBOTS)
def test_render(campus: str | Path, n_robots: int, capsys: pytest.CaptureFixture[str]) -> None:
    pzt.render_test(functools.partial(campus_delivery_v0.env, campus=campus, n_robots=n_robots, cell_px=8))
    out = capsys.readouterr().out
    assert "robot_0" in out  # human mode printed the text frames
    # render_test calls render() 5 times in human mode; reset() and at least one step() printed as well.
    assert len(re.findall(r"^step \d+", out, flags=re.MULTILINE)) >= 5 + 1 + 1


def test_registry() -> None:
    par = pettingzoo.make("parallel", envs.ENV_ID, n_robots=2, campus="reference")
    aec = pettingzoo.make("aec", "multicas/campus_delivery_v0", n_robots=2, campus="reference")
    assert isinstance(par, envs.CampusDeliveryEnv)
    assert isinstance(aec, pettingzoo.AECEnv)
    assert isinstance(aec.unwrapped, envs.CampusDeliveryEnv)
    assert par.possible_agents == ["robot_0", "robot_1"]


def test_raw_env_is_parallel_to_aec_once(tiny8_path: Path) -> None:
    raw = campus_delivery_v0.raw_env(campus=tiny8_path, n_robots=3, max_cycles=60)
    assert isinstance(raw, OrderEnforcingWrapper)
    assert isinstance(raw.env, parallel_to_aec_wrapper)
    assert isinstance(raw.env.env, envs.CampusDeliveryEnv)
    assert aec_to_parallel(raw) is raw.unwrapped  # PettingZoo unwraps it instead of converting back
    assert envs.raw_env is campus_delivery_v0.raw_env
    pzt.api_test(raw, num_cycles=100)
    # env() adds no second OrderEnforcingWrapper (nor any other wrapper) on top.
    layers = []
    current = campus_delivery_v0.env(campus=tiny8_path, n_robots=3)
    while isinstance(current, BaseWrapper | parallel_to_aec_wrapper):
        layers.append(type(current))
        current = current.env
    assert layers == [OrderEnforcingWrapper, parallel_to_aec_wrapper]
    assert isinstance(current, envs.CampusDeliveryEnv)
