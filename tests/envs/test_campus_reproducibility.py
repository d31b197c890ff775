"""Reproducibility of campus_delivery_v0: Gymnasium seeding, determinism, and pickled copies that step alike."""

from __future__ import annotations

import copy
import pickle
import threading
from collections.abc import Callable

import numpy as np
import pytest
from gymnasium.utils import seeding
from gymnasium.utils.env_checker import data_equivalence

from envs import ApproveAll, CampusDeliveryEnv, campus_delivery_v0, parallel_env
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


class LockedAuthority(ApproveAll):
    """An authority holding a lock, as the operator pools do (like a live Zenoh session, it cannot be pickled)."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()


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


class BatchingAuthority(QueryKeyedAuthority):
    """The same answers, asked a step at a time (``request_many``): records every batch it is given."""

    def __init__(self) -> None:
        super().__init__()
        self.batches: list[list[FeedbackQuery]] = []

    def request_many(self, queries: list[FeedbackQuery]) -> list[FeedbackAnswer]:
        self.batches.append(list(queries))
        return [self.request(q) for q in queries]


def test_a_step_asks_its_questions_together_and_steps_exactly_as_one_question_at_a_time(reference_campus) -> None:
    """Eight robots on the reference campus for 600 steps: an authority that takes a step's questions at once
    sees the same queries (features sensed before anyone acts) and the env steps identically."""

    def make(authority: QueryKeyedAuthority) -> CampusDeliveryEnv:
        return parallel_env(campus=reference_campus, n_robots=8, max_cycles=150, authority=authority)

    one, many = QueryKeyedAuthority(), BatchingAuthority()
    first, second = _rollout(make(one), 11, 600), _rollout(make(many), 11, 600)
    for a, b in zip(first, second, strict=True):
        assert data_equivalence(a, b, exact=True)
    assert many.calls == one.calls > 300
    assert max(len(batch) for batch in many.batches) >= 4  # several robots ask in one step
    assert all(len({q.step for q in batch}) == 1 for batch in many.batches)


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


# -- pickling ------------------------------------------------------------------------------------------------


def _drive(env: CampusDeliveryEnv, actions_rng: np.random.Generator, obs: dict, steps: int) -> list:
    """``steps`` steps of random legal actions; a finished episode is followed by a reset without seed."""
    trace: list = []
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            trace.append((obs, infos))
        out = env.step(random_legal(actions_rng, obs, env.agents))
        obs = out[0]
        trace.append(out)
    return trace


COPIES: dict[str, Callable[[CampusDeliveryEnv], CampusDeliveryEnv]] = {
    "pickle": lambda env: pickle.loads(pickle.dumps(env)),
    "deepcopy": copy.deepcopy,
}


@pytest.mark.parametrize("how", list(COPIES))
@pytest.mark.parametrize("authority", [ApproveAll, QueryKeyedAuthority])
@pytest.mark.parametrize("steps_before", [0, 17, 60])
def test_a_copy_steps_like_the_original(
    tiny8_campus: Campus, how: str, authority: Callable[[], object], steps_before: int
) -> None:
    """Copied right after reset, mid-episode or in a later episode, the copy and the original then agree exactly."""
    env = parallel_env(campus=tiny8_campus, n_robots=4, max_cycles=45, authority=authority(), render_mode="rgb_array")
    obs, _ = env.reset(seed=5)
    history = _drive(env, np.random.default_rng(0), obs, steps_before)
    if history:
        obs = history[-1][0]
    twin = COPIES[how](env)
    assert twin is not env
    assert twin.authority is not env.authority
    assert (twin.steps, twin.episode, twin.agents) == (env.steps, env.episode, env.agents)
    assert twin.np_random_seed == env.np_random_seed == 5
    assert twin.np_random.bit_generator.state == env.np_random.bit_generator.state
    assert np.array_equal(twin.render(), env.render())
    # The copy keeps the env's invariants: stable spaces and an immutable campus (and read-only masks, below).
    for agent in twin.possible_agents:
        assert twin.observation_space(agent) is twin.observation_space(agent)
        assert twin.action_space(agent) is twin.action_space(agent)
    with pytest.raises(TypeError):
        twin.campus.offices["z"] = (0, 0)
    # Then the same actions give the same observations, rewards, terminations, truncations and infos,
    # across the end of the episode and the next one (reset without a seed continues the copied stream).
    ours = _drive(env, np.random.default_rng(1), obs, 120)
    theirs = _drive(twin, np.random.default_rng(1), obs, 120)
    assert len(ours) == len(theirs) > 120
    for a, b in zip(ours, theirs, strict=True):
        assert data_equivalence(a, b, exact=True)
    assert twin.authority.calls == env.authority.calls > 0
    masks = [o["action_mask"] for out in theirs for o in out[0].values()]
    assert masks
    assert not any(mask.flags.writeable for mask in masks)


def test_a_fresh_env_pickles_too(tiny8_campus: Campus) -> None:
    env = parallel_env(campus=tiny8_campus, n_robots=3)
    twin = pickle.loads(pickle.dumps(env))
    assert data_equivalence(env.reset(seed=9), twin.reset(seed=9), exact=True)


def test_the_aec_env_pickles_mid_cycle(tiny8_campus: Campus) -> None:
    env = campus_delivery_v0.env(campus=tiny8_campus, n_robots=3, max_cycles=30, authority=QueryKeyedAuthority())
    env.reset(seed=4)
    rng = np.random.default_rng(2)

    def turn(aec, u: float) -> tuple:
        """What the selected agent sees, then its action (a random legal one, None when it is done)."""
        seen = aec.last()
        obs, _, terminated, truncated, _ = seen
        legal = np.flatnonzero(obs["action_mask"])
        aec.step(None if terminated or truncated else int(legal[int(u * len(legal))]))
        return (aec.agent_selection, *seen) if aec.agents else seen

    for u in rng.random(7):  # 7 turns of 3 robots: in the middle of a cycle
        turn(env, u)
    twin = pickle.loads(pickle.dumps(env))
    assert twin.agent_selection == env.agent_selection
    turns = 0
    while env.agents:
        u = rng.random()
        assert data_equivalence(turn(env, u), turn(twin, u), exact=True)
        turns += 1
    assert twin.agents == []
    assert turns > 30
    assert env.unwrapped.steps == twin.unwrapped.steps > 10


def test_an_authority_that_holds_a_lock_does_not_pickle(tiny8_campus: Campus) -> None:
    """As the env card says: such authorities (and live Zenoh sessions) are not picklable, so neither is the env."""
    env = parallel_env(campus=tiny8_campus, n_robots=1, authority=LockedAuthority())
    env.reset(seed=0)
    with pytest.raises(TypeError, match=r"cannot pickle '_thread\.lock'"):
        pickle.dumps(env)
