"""Reproducibility of campus_delivery_v0: Gymnasium seeding and determinism."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import data_equivalence

from envs import CampusDeliveryEnv, campus_delivery_v0, parallel_env
from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.types import AnswerStatus

_STATUSES = (AnswerStatus.OK, AnswerStatus.OK, AnswerStatus.BUSY, AnswerStatus.OK, AnswerStatus.TIMEOUT)
_SIGNALS = {0: (None,), 1: ("approve", "disapprove", "approve"), 2: ("none", "override")}


class QueryKeyedAuthority:
    """A picklable authority whose answer depends only on the query; counts its calls and resets."""

    def __init__(self) -> None:
        self.calls = 0
        self.resets = 0

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        self.calls += 1
        key = query.step + 3 * query.robot_index + query.episode
        status = _STATUSES[key % len(_STATUSES)]
        if status is not AnswerStatus.OK:
            return FeedbackAnswer(status=status, operator=None)
        signals = _SIGNALS[query.level]
        return FeedbackAnswer(status=status, signal=signals[key % len(signals)], operator=f"op_{key % 2}")

    def reset(self) -> None:
        self.resets += 1


def random_legal(rng: np.random.Generator, obs: dict[str, dict[str, np.ndarray]], agents: list[str]) -> dict:
    return {a: int(rng.choice(np.flatnonzero(obs[a]["action_mask"]))) for a in agents}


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
        return parallel_env(campus=tiny8_campus, n_robots=3, max_cycles=120, authority=QueryKeyedAuthority())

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
