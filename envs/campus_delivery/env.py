"""The PettingZoo adapter of the campus world: spaces, actions with levels, the authority, costs.

The public, versioned entry points (and the env card) are in :mod:`envs.campus_delivery_v0`; this
module holds the implementation. The world itself is :mod:`envs.campus_delivery.world`.
"""

from __future__ import annotations

import logging
import operator as _operator
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, SupportsIndex

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from envs.campus_delivery.actions import N_ENV_ACTIONS
from envs.campus_delivery.authority import ApproveAll
from envs.campus_delivery.config import (
    ENV_NAME,
    RENDER_MODES,
    EnvConfig,
    check_max_cycles,
    check_tasks,
    load_campus_argument,
)
from envs.campus_delivery.layout import Layout, build_layout
from envs.campus_delivery.observations import build_observation_tables
from envs.campus_delivery.outcome import Outcome, outcome_table, resolve_outcome
from envs.campus_delivery.render import Renderer
from envs.campus_delivery.world import World
from multicas.autonomy import CostModel
from multicas.campus import Campus
from multicas.errors import ConfigError, MulticasError
from multicas.messages import Authority, FeedbackQuery, request_all
from multicas.types import ACTIONS, N_LEVELS, AnswerStatus, ResetInfo, StepInfo

logger = logging.getLogger(__name__)

_OK = AnswerStatus.OK
#: The domain cost of one action of a robot not yet at its goal.
DOMAIN_COST = 1.0
#: One robot's observation: ``observation`` (the vector) and ``action_mask``.
Observation = dict[str, np.ndarray]


def _seed_value(seed: SupportsIndex) -> int:
    """``seed`` as the int Gymnasium's seeding takes (numpy integers included)."""
    try:
        value = _operator.index(seed)
    except TypeError:
        raise ConfigError(f"{ENV_NAME}: seed must be an integer >= 0 or None, got {seed!r}") from None
    if value < 0:
        raise ConfigError(f"{ENV_NAME}: seed must be an integer >= 0 or None, got {seed!r}")
    return value


class CampusDeliveryEnv(ParallelEnv[str, Observation, int]):
    """Delivery robots on one shared campus, acting at levels of autonomy (env card: campus_delivery_v0).

    Args:
        campus: a built-in campus name, a campus TOML path, or a :class:`~multicas.campus.Campus`.
        n_robots: number of robots (1 .. number of offices).
        max_cycles: env steps before every robot still out is truncated.
        tasks: None for random tasks, or one (start office, goal office) pair of letters per robot.
        render_mode: None, "human" (prints the text frame at every reset and step), "ansi" or "rgb_array".
        authority: who answers feedback queries (:class:`multicas.messages.Authority`); default
            :class:`~envs.campus_delivery.authority.ApproveAll`.
        costs: the cost model (:class:`multicas.autonomy.CostModel`).
        door_hold_steps: steps a door stays open after its cell empties (default: the campus's).
        run: the run id written into feedback queries.
        cell_px: pixels per cell in rgb_array frames.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 - PettingZoo's convention is a class-level dict
        "render_modes": list(RENDER_MODES),
        "name": ENV_NAME,
        "is_parallelizable": True,
        "render_fps": 4,
    }

    def __init__(
        self,
        campus: str | Path | Campus = "large",
        n_robots: int = 4,
        max_cycles: int = 500,
        tasks: Sequence[tuple[str, str]] | None = None,
        render_mode: str | None = None,
        authority: Authority | None = None,
        costs: CostModel | None = None,
        door_hold_steps: int | None = None,
        run: str = "",
        cell_px: int = 16,
    ) -> None:
        loaded = load_campus_argument(campus)
        self.config = EnvConfig(
            campus=loaded,
            n_robots=n_robots,
            tasks=None if tasks is None else check_tasks(loaded, n_robots, tasks),
            render_mode=render_mode,
            door_hold_steps=loaded.door_hold_steps if door_hold_steps is None else door_hold_steps,
            costs=CostModel() if costs is None else costs,
            run=run,
            cell_px=cell_px,
        )
        if authority is None:
            authority = ApproveAll()
        elif not isinstance(authority, Authority):
            raise ConfigError(f"{ENV_NAME}: authority must have request(query) and reset(), got {authority!r}")
        self.authority: Authority = authority
        self.campus = loaded
        self.render_mode = render_mode
        self.max_cycles = max_cycles
        self.layout: Layout = build_layout(loaded)
        self.world = World(self.layout, int(n_robots), int(self.config.door_hold_steps))
        self.possible_agents = [f"robot_{i}" for i in range(n_robots)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self._np_random: np.random.Generator | None = None
        self._np_random_seed: int | None = None
        self._episode = -1
        self._steps = 0
        self._done = [False] * n_robots
        self._renderer: Renderer | None = None
        self._outcomes = outcome_table(self.config.costs)
        self._level3_outcome = self._outcomes[(3, None, None)]
        # The common case is looked up without hashing the status (an Enum hashes in Python): per level,
        # the "ok" answers whose signal the level can have, by signal.
        valid_ok = [(key, o) for key, o in self._outcomes.items() if key[1] is _OK and o.status is _OK]
        self._ok_outcomes = tuple(
            {signal: o for (lv, _, signal), o in valid_ok if lv == level} for level in range(N_LEVELS - 1)
        )
        tables = build_observation_tables(self.layout)
        #: The observation's feature columns, (kind, feature) in order.
        self.feature_columns: tuple[tuple[str, str], ...] = tables.columns
        self._nvec = tables.nvec
        self._obs_base = tables.base
        self._obs_table = tables.base.copy()
        self._masks = tables.masks
        self._poses = tables.poses
        self._global_columns = tables.global_columns
        self._global_codes = tables.global_codes
        self._goal_vec = [np.zeros(len(self._nvec), dtype=np.int64) for _ in range(n_robots)]
        self._action_spaces = {a: spaces.Discrete(N_ENV_ACTIONS) for a in self.possible_agents}
        self._observation_spaces = {
            a: spaces.Dict(
                {
                    "observation": spaces.MultiDiscrete(self._nvec),
                    "action_mask": spaces.Box(0, 1, (N_ENV_ACTIONS,), np.int8),
                }
            )
            for a in self.possible_agents
        }

    # -- spaces ------------------------------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Dict:
        """The observation space of ``agent`` (the same object on every call)."""
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        """The action space of ``agent``: Discrete(28), action = domain action index * 4 + level."""
        return self._action_spaces[agent]

    # -- episode -----------------------------------------------------------------------------------

    @property
    def max_cycles(self) -> int:
        """Env steps before every robot still out is truncated; the one copy of this limit.

        PettingZoo's ``parallel_api_test`` sets it; setting it checks the value.

        Raises:
            ConfigError: on setting anything but an integer >= 1.
        """
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._max_cycles = check_max_cycles(value)

    @property
    def episode(self) -> int:
        """The current episode number (-1 before the first reset)."""
        return self._episode

    @property
    def steps(self) -> int:
        """Env steps taken in the current episode."""
        return self._steps

    @property
    def np_random(self) -> np.random.Generator:
        """The env's random generator, as in Gymnasium: seeded from entropy on first use if never seeded."""
        if self._np_random is None:
            self._np_random, self._np_random_seed = seeding.np_random()
        return self._np_random

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        self._np_random = value
        self._np_random_seed = -1

    @property
    def np_random_seed(self) -> int:
        """The seed of :attr:`np_random` (-1 if it was assigned directly), as in Gymnasium."""
        if self._np_random_seed is None:
            self._np_random, self._np_random_seed = seeding.np_random()
        return self._np_random_seed

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Observation], dict[str, ResetInfo]]:
        """Start an episode; reseeds only when ``seed`` is given (else the random stream continues).

        Options: ``episode`` (int, the episode number to use from now on) and ``tasks`` (fixed tasks
        for this episode only). Other keys are ignored.

        Raises:
            ConfigError: a seed that is not an integer >= 0, or a bad option.
        """
        if seed is not None:
            self.np_random, self._np_random_seed = seeding.np_random(_seed_value(seed))
        rng = self.np_random
        options = options or {}
        if "episode" in options:
            episode = options["episode"]
            if not isinstance(episode, int | np.integer) or isinstance(episode, bool) or episode < 0:
                raise ConfigError(f"{ENV_NAME}: reset option episode must be an integer >= 0, got {episode!r}")
            self._episode = int(episode)
        else:
            self._episode += 1
        tasks = self.config.tasks
        if options.get("tasks") is not None:
            tasks = check_tasks(self.campus, self.world.n_robots, options["tasks"])
        offices = self.layout.offices
        if tasks is None:
            cells = list(offices.values())
            n = self.world.n_robots
            start_idx = rng.permutation(len(cells))[:n].tolist()
            goal_draw = rng.integers(len(cells) - 1, size=n).tolist()
            starts = [cells[s] for s in start_idx]
            goals = [cells[g + 1 if g >= s else g] for s, g in zip(start_idx, goal_draw, strict=True)]
        else:
            starts = [offices[s] for s, _ in tasks]
            goals = [offices[g] for _, g in tasks]
        world = self.world
        world.reset(rng, starts, goals)
        table = self._obs_base.copy()
        for col, codes, feature in zip(
            self._global_columns, self._global_codes, self.campus.global_features, strict=True
        ):
            table[:, col] = codes[world.globals[feature]]
        self._obs_table = table
        for i, vec in enumerate(self._goal_vec):
            vec[3], vec[4] = self.layout.row_col(world.goal[i])
        self.authority.reset()
        self._steps = 0
        self._done = [False] * world.n_robots
        self.agents = self.possible_agents[:]
        observations: dict[str, Observation] = {}
        infos: dict[str, ResetInfo] = {}
        for i, name in enumerate(self.agents):
            s = world.situation(i)
            observations[name] = {"observation": table[s] + self._goal_vec[i], "action_mask": self._masks[s]}
            infos[name] = {
                "pose": self._poses[s],
                "globals": dict(world.globals),
                "start": self.layout.row_col(world.start[i]),
                "goal": self.layout.row_col(world.goal[i]),
                "episode": self._episode,
            }
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def _decode(self, actions: Mapping[str, Any]) -> list[tuple[str, int, int, int]]:
        """Validate the action dict before anything moves; (agent, robot, action index, level) in order."""
        if not isinstance(actions, Mapping):
            raise ConfigError(f"{ENV_NAME}: step() takes a dict agent -> action, got {type(actions).__name__}")
        out: list[tuple[str, int, int, int]] = []
        index = self._index
        for name in self.agents:
            try:
                value = actions[name]
            except KeyError:
                raise ConfigError(f"{ENV_NAME}: step(): no action for live agent {name!r}") from None
            try:
                v = _operator.index(value)
            except TypeError:
                raise ConfigError(f"{ENV_NAME}: step(): action of {name} must be an integer, got {value!r}") from None
            if not 0 <= v < N_ENV_ACTIONS:
                raise ConfigError(f"{ENV_NAME}: step(): action of {name} must lie in 0..{N_ENV_ACTIONS - 1}, got {v}")
            a, level = divmod(v, N_LEVELS)
            out.append((name, index[name], a, level))
        if len(actions) > len(out):
            extra = sorted(set(actions) - set(self.agents), key=str)
            raise ConfigError(f"{ENV_NAME}: step(): actions for agents that are not live: {extra}")
        return out

    def step(
        self, actions: Mapping[str, Any]
    ) -> tuple[dict[str, Observation], dict[str, float], dict[str, bool], dict[str, bool], dict[str, StepInfo]]:
        """Every live robot takes its (action, level); see the env card for the semantics."""
        rng = self._np_random
        if rng is None or self._episode < 0:
            raise MulticasError(f"{ENV_NAME}: call reset() before step()")
        if not self.agents:
            return {}, {}, {}, {}, {}
        decoded = self._decode(actions)
        world = self.world
        step_no = self._steps
        episode = self._episode
        run = self.config.run
        authority = self.authority
        ok_outcomes = self._ok_outcomes
        level3 = self._level3_outcome
        domain = DOMAIN_COST
        rewards: dict[str, float] = {}
        # What each robot senses before acting: the same before anyone acts (a robot's situation changes only
        # by its own action within a step), so the step's questions are asked together (request_all).
        sensed = [world.situation_features(world.situation(i)) for _, i, _, _ in decoded]
        questions = [
            FeedbackQuery(run=run, robot=name, robot_index=i, episode=episode, step=step_no, action=ACTIONS[a],
                          level=level, features=dict(features))
            for (name, i, a, level), features in zip(decoded, sensed, strict=True) if level < 3
        ]  # fmt: skip
        answers = iter(request_all(authority, questions))
        # Per robot, in order: what it sensed before acting, who answered, and how its action turned out.
        acted: list[tuple[str, int, int, int, dict[str, str], str | None, Outcome]] = []
        for (name, i, a, level), features in zip(decoded, sensed, strict=True):
            if level < 3:
                answer = next(answers)
                operator = answer.operator
                status = answer.status
                outcome = ok_outcomes[level].get(answer.signal) if status is _OK else None
                if outcome is None:
                    outcome = self._resolve(name, level, status, answer.signal)
            else:
                operator, outcome = None, level3
            if outcome.happens:
                world.act(i, a)
            rewards[name] = -(domain + outcome.autonomy_cost + outcome.human_cost)
            acted.append((name, i, a, level, features, operator, outcome))
        world.end_step(rng)
        self._steps = step_no + 1
        truncate = self._steps >= self._max_cycles
        table = self._obs_table
        masks = self._masks
        poses = self._poses
        goal_vec = self._goal_vec
        cells, goals = world.cell, world.goal
        globals_ = world.globals
        observations: dict[str, Observation] = {}
        terminations: dict[str, bool] = {}
        truncations: dict[str, bool] = {}
        infos: dict[str, StepInfo] = {}
        live: list[str] = []
        for name, i, a, level, features, operator, outcome in acted:
            s = world.situation(i)
            at_goal = cells[i] == goals[i]
            observations[name] = {"observation": table[s] + goal_vec[i], "action_mask": masks[s]}
            # A literal, which mypy checks against StepInfo: calling StepInfo(...) is a slower dict() call.
            infos[name] = {
                "signal": outcome.signal,
                "operator": operator,
                "status": outcome.status,
                "action": ACTIONS[a],
                "level": level,
                "cost": {"domain": domain, "autonomy": outcome.autonomy_cost, "human": outcome.human_cost},
                "features": dict(features),
                "pose": poses[s],
                "globals": dict(globals_),
                "waited": outcome.waited,
                "step": step_no,
                "at_goal": at_goal,
            }
            terminations[name] = at_goal
            truncations[name] = truncate and not at_goal
            if at_goal:
                self._done[i] = True
            elif not truncate:
                live.append(name)
        self.agents = live
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def _resolve(self, name: str, level: int, status: AnswerStatus, signal: str | None) -> Outcome:
        """The outcome of an answer other than "ok" with a signal the level can have; warns if it is an error."""
        outcome = self._outcomes.get((level, status, signal))
        if outcome is None:  # a signal outside Signal
            outcome = resolve_outcome(level, status, signal, self.config.costs)
        if outcome.status is not status:
            logger.warning(
                "%s: authority gave signal %r at level %d for %s; treated as an error", ENV_NAME, signal, level, name
            )
        return outcome

    # -- rendering ---------------------------------------------------------------------------------

    def render(self) -> str | np.ndarray | None:
        """Render per ``render_mode``: "ansi" -> str, "rgb_array" -> (H, W, 3) uint8, "human" -> print.

        In "human" mode reset() and step() call it themselves, as in Gymnasium.
        """
        if self.render_mode is None:
            logger.warning("%s: render() called without a render_mode; nothing to do", ENV_NAME)
            return None
        if self._episode < 0:
            raise MulticasError(f"{ENV_NAME}: call reset() before render()")
        if self._renderer is None:
            self._renderer = Renderer(self.layout, self.config.cell_px)
        snapshot = self.world.snapshot()
        if self.render_mode == "rgb_array":
            return self._renderer.rgb(snapshot)
        text = self._renderer.ansi(snapshot, self.possible_agents, self._done)
        if self.render_mode == "ansi":
            return text
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
        return None

    def close(self) -> None:
        """Nothing to release (no window, no connection)."""

    # Pickling copies the env as it is, episode state, random stream and authority included (EzPickle
    # would rebuild it from the constructor arguments and lose the episode).
    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled env; the shared action masks are read-only again (numpy unpickles them writeable)."""
        self.__dict__.update(state)
        for mask in self._masks:
            mask.setflags(write=False)

    def __repr__(self) -> str:
        return f"{ENV_NAME}(campus={self.campus.name!r}, n_robots={self.world.n_robots})"


__all__ = ["CampusDeliveryEnv"]
