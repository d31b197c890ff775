"""Campus delivery (v0): delivery robots share one campus and act at levels of autonomy.

Each robot carries a delivery from its start office to its goal office across a campus of corridors,
doors and crosswalks. Every action is a pair (domain action, level of autonomy); at levels 0, 1 and 2
a human is involved, through an injected *authority*, and the env applies the answer with the
semantics of Eq. (1) of Basich et al., "Improving Competence for Reliable Autonomy" (2020).

| | |
|---|---|
| Import | ``from envs import campus_delivery_v0``; registered as ``multicas/campus_delivery-v0`` |
| Actions | Discrete(28) |
| Parallel API | yes (``parallel_env``); AEC through ``parallel_to_aec`` (``env``, ``raw_env``) |
| Agents | ``robot_0`` .. ``robot_{n-1}`` |
| Observation | Dict(observation: MultiDiscrete, action_mask: Box(0, 1, (28,), int8)) |
| Render modes | human, ansi, rgb_array |

## Agents
``n_robots`` robots, ``robot_i``. A robot that reaches its goal terminates and leaves ``agents``
(in the step it arrives it still gets its observation, reward and info); at ``max_cycles`` every robot
still out is truncated. Finished robots stay where they are (on their goal office).

## Actions
``action = domain_action_index * 4 + level`` with the domain actions of
:data:`multicas.types.ACTIONS` (0 north, 1 east, 2 south, 3 west, 4 open, 5 cross, 6 wait) and the
level 0 (no autonomy), 1 (verified), 2 (supervised), 3 (unsupervised). Use
:func:`encode_action` / :func:`decode_action`. Physics (the robot model of :mod:`multicas.domain`):
moves are deterministic; a move into a wall or off the grid is a no-op; entering a door or crosswalk
cell sets the robot's heading to its direction of motion; a closed door and a crosswalk block the move
in the heading until ``open`` (the door opens) / ``cross`` (the robot moves to the cell beyond the
crosswalk); ``wait`` does nothing; any other inapplicable action is a no-op.

Shared semantics (the world is richer than each robot's model):

- a door opened stays open while a robot is in its cell and ``door_hold_steps`` more steps after it
  empties, for every robot; a robot entering an open door sees it open;
- each crosswalk has one traffic process (campus ``traffic_matrix``, rows = current value) that moves
  every env step from a start drawn from ``traffic_entry`` at reset; everyone there sees the same value;
- at most one robot per door or crosswalk cell: robots act in index order, and a move or cross into an
  occupied one is a no-op that step (the robot waits); offices and free cells hold any number;
- global features (e.g. time of day) are drawn uniformly once per episode, the same for all robots.

Levels and the authority: at level 0, 1 or 2 the env asks the authority exactly once for that robot in
that step (never at level 3): ``authority.request(FeedbackQuery)``, or, when the authority has it,
``authority.request_many(queries)`` with all the step's questions in robot index order, which must answer
as requesting each in that order would (:func:`multicas.messages.request_all`; every situation is sensed
before anyone acts, and only a robot's own action changes it within a step). The query carries ``run``, ``robot``,
``robot_index``, ``episode``, ``step`` (0-based, the step being taken), ``action`` (name), ``level``
and ``features``: the complete feature values of the robot's situation before it acts (its door's or
crosswalk's features with the current state / traffic, plus every global feature; only the globals on
plain cells). The answer (:class:`multicas.messages.FeedbackAnswer`) is applied as follows:

- status ``ok``, level 0: the human performs the action (it happens; a signal is ignored);
- status ``ok``, level 1: ``approve``: the action happens; ``disapprove``: the robot stays;
- status ``ok``, level 2: ``none``: the action happens; ``override``: the human takes over and the
  action happens anyway (tau, the most likely outcome, is the world's outcome here);
- status ``busy`` (every operator is busy): the robot does not act this step, ``waited=True``;
- status ``timeout`` or ``error``: no approval, the robot stays.

An "ok" answer at level 1 or 2 with a signal the level cannot have (e.g. override at level 1, or
none) counts as "error" and is logged as a warning. The rule, with its costs, is the pure function
:func:`envs.campus_delivery.outcome.resolve_outcome`.

## Observations
``observation`` = ``[row, col, heading + 1 (0 = none), goal_row, goal_col, f_1, ..., f_k]`` where the
``f_j`` are the complete feature space in the order door features, crosswalk features, global
features (as declared by the campus); each holds the value index + 1 of what the robot senses in its
cell, 0 = not applicable (door features off doors, crosswalk features off crosswalks). Global features
are sensed everywhere. The column names are ``env.feature_columns``. ``action_mask`` marks the
physically meaningful domain actions at all four levels: moves that hit neither a wall, the grid edge
nor a blocked heading, ``open`` only at a closed door, ``cross`` only at a crosswalk, ``wait`` always.
The masks are shared read-only arrays.

## Rewards
``reward = -(domain + autonomy + human)``: domain cost 1 per action of a robot not yet at its goal;
autonomy cost ``costs.autonomy_cost[level]`` (mu); human cost ``costs.human_cost[level]`` (rho,
default 10 / 2 / 1 / 0) plus ``costs.override_cost`` on an override at level 2. A busy answer costs
the domain cost only; a timeout or error costs domain + mu + rho of the level.

``info`` per robot after a step, a :class:`multicas.types.StepInfo`: ``signal`` (str or None; None at
levels 0 and 3 and without a valid answer), ``operator``, ``status`` (a
:class:`multicas.types.AnswerStatus`, a StrEnum that reads and serialises as ``"ok"`` / ``"busy"`` /
``"timeout"`` / ``"error"``; None when no human was involved), ``action`` (name), ``level``, ``cost``
(domain / autonomy / human), ``features`` (the complete features where the action was taken, before
moving), ``pose`` (row, col, heading, dyn) after the step (heading -1 and dyn "" on plain cells, dyn =
the door state or the traffic value), ``globals``, ``waited``, ``step``, ``at_goal``. After ``reset``,
a :class:`multicas.types.ResetInfo`: ``pose``, ``globals``, ``start`` (row, col), ``goal`` (row, col),
``episode``.

## Arguments
``parallel_env(campus="large", n_robots=4, max_cycles=500, tasks=None, render_mode=None,
authority=None, costs=None, door_hold_steps=None, run="", cell_px=16)``

- ``campus``: built-in name (``small``, ``large``, ``reference``), a campus TOML path, or a Campus.
- ``n_robots``: 1 .. the number of offices.
- ``max_cycles``: steps before truncation. ``env.max_cycles`` is its one copy; setting it (PettingZoo's
  ``parallel_api_test`` does) checks the value and applies from the next step.
- ``tasks``: None = random (each robot a distinct start office and a goal office other than its
  start, drawn at reset), or one ``(start_letter, goal_letter)`` per robot;
  ``reset(options={"tasks": [...]})`` overrides them for one episode.
- ``render_mode``: None, ``human`` (prints the text frame at every ``reset()`` and ``step()``, and on
  ``render()``), ``ansi`` (``render()`` returns it as a str), ``rgb_array`` (a uint8 image).
- ``authority``: a :class:`multicas.messages.Authority`; default :class:`ApproveAll` (instant, always yes).
- ``costs``: a :class:`multicas.autonomy.CostModel`.
- ``door_hold_steps``: override of the campus's door hold time.
- ``run``: the run id put into feedback queries.
- ``cell_px``: pixels per cell of rgb_array frames.

Bad arguments raise :class:`multicas.errors.ConfigError` with a one-line reason.

Seeding follows Gymnasium: ``reset(seed=n)`` reseeds ``env.np_random`` with
``gymnasium.utils.seeding.np_random(n)`` (the stream of ``numpy.random.default_rng(n)``; then
``env.np_random_seed == n``), ``reset()`` continues the stream, and a first ``reset()`` without a seed
seeds from entropy. Draws at reset: random tasks (start permutation, then goals), global features,
initial traffic; one uniform number per crosswalk per step. ``reset(options={"episode": n})`` sets the
episode counter (otherwise it counts up from 0 at every reset).

``pickle`` and ``copy.deepcopy`` copy the env as it is, mid-episode too: the copy has the episode state,
the random stream and the authority's state, and steps exactly like the original. The authority is
copied with the env: :class:`ApproveAll` can be, an authority holding a lock or a live Zenoh session (as
the operator pools do) cannot, and pickling the env then raises ``TypeError``.

:func:`save_episode` writes ``rgb_array`` frames to a PNG strip or a GIF.

## Version History
- v0: initial release (multicas 0.1.0).
"""

from __future__ import annotations

from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils import parallel_to_aec

from envs.campus_delivery.actions import N_ENV_ACTIONS, decode_action, encode_action
from envs.campus_delivery.authority import ApproveAll
from envs.campus_delivery.config import ENV_NAME
from envs.campus_delivery.env import CampusDeliveryEnv
from envs.campus_delivery.render import save_episode

#: The registry id (``pettingzoo.make("parallel", ENV_ID)``).
ENV_ID = "multicas/campus_delivery-v0"


def parallel_env(**kwargs: Any) -> CampusDeliveryEnv:
    """The parallel env; keyword arguments as in the env card."""
    return CampusDeliveryEnv(**kwargs)


def raw_env(**kwargs: Any) -> AECEnv:
    """The AEC env: ``parallel_to_aec(parallel_env(**kwargs))``, PettingZoo's form for a parallel env.

    ``parallel_to_aec`` returns it inside PettingZoo's ``OrderEnforcingWrapper`` already.
    """
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs: Any) -> AECEnv:
    """The AEC env: :func:`raw_env`, with no wrapper added.

    PettingZoo's usual wrappers add nothing here: ``raw_env`` is already inside ``OrderEnforcingWrapper``;
    the env checks every action itself and raises ``ConfigError``, where ``AssertOutOfBoundsWrapper``
    would use ``assert`` (dropped under ``python -O``) and slowed the AEC loop of ``benchmarks/env.py``
    by about 20%; and ``ansi`` is a render mode of the env, so ``CaptureStdoutWrapper`` is not needed.
    """
    return raw_env(**kwargs)


__all__ = [
    "ENV_ID",
    "ENV_NAME",
    "N_ENV_ACTIONS",
    "ApproveAll",
    "CampusDeliveryEnv",
    "decode_action",
    "encode_action",
    "env",
    "parallel_env",
    "raw_env",
    "save_episode",
]
