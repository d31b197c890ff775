"""The autonomy model <L, kappa, mu> and the cost parts of the human feedback model.

kappa (``allowed_levels``) is stored as the highest allowed level per state-action, every lower level
being allowed too: ``{0, 1}`` is 1 and ``{0, 1, 2, 3}`` is 3. The gated kappa update moves it one step
after an episode using only the robot's learned feedback profile and value function (no oracle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from multicas.errors import ConfigError
from multicas.types import N_LEVELS


@dataclass(frozen=True, slots=True, kw_only=True)
class CostModel:
    """Costs aggregated linearly into the CAS cost: C + mu + rho (Eq. 2 with a linear g).

    Attributes:
        human_cost: rho per level 0..3, on top of the domain cost (paper / pyCAS: 10, 2, 1, 0).
        override_cost: extra human cost of an override at level 2: the human takes over, which is the
            work of level 0; so supervising an action the human would stop is not free.
        autonomy_cost: mu per level 0..3 (0 by default, as in the paper's experiments).
        failure_cost: what acting alone costs where the human would have overridden, charged by the
            truth-side evaluation only (the world does not simulate failures; see
            :func:`multicas.competence.policy_values`). 20 = the work of an override (10) plus the work
            of doing the action again (rho at level 0, 10): an unprevented failure is at least as bad as a
            prevented one.
    """

    human_cost: tuple[float, float, float, float] = (10.0, 2.0, 1.0, 0.0)
    override_cost: float = 10.0
    autonomy_cost: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    failure_cost: float = 20.0

    def __post_init__(self) -> None:
        for name in ("human_cost", "autonomy_cost"):
            value = getattr(self, name)
            if len(value) != N_LEVELS or any(v < 0 for v in value):
                raise ConfigError(f"{name} must be {N_LEVELS} non-negative numbers, got {value!r}")
        for name in ("override_cost", "failure_cost"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)!r}")

    def level_costs(self) -> np.ndarray:
        """rho + mu per level 0..3: what a level adds to the domain cost (before an override's cost)."""
        return np.asarray(self.human_cost, dtype=float) + np.asarray(self.autonomy_cost, dtype=float)


@dataclass(frozen=True, slots=True, kw_only=True)
class KappaUpdate:
    """Settings of the gated kappa update (no oracle: the gates read the learned profile only).

    Attributes:
        raise_gate: level 3 is allowed only if the learned P(no override at level 2) is at least this.
        lower_gate: level 0 alone is allowed only if the learned P(approve at level 1) is at most this.
        persistence: probability of taking a step towards the level the value function prefers.
    """

    raise_gate: float = 0.95
    lower_gate: float = 0.25
    persistence: float = 0.75

    def __post_init__(self) -> None:
        for name in ("raise_gate", "lower_gate", "persistence"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"{name} must lie in [0, 1], got {getattr(self, name)!r}")


def initial_allowed_levels(flagged: np.ndarray) -> np.ndarray:
    """Initial kappa: {0, 1} for obstacle state-actions, every level elsewhere. Shape (n_states, N_ACTIONS)."""
    return np.where(flagged, 1, N_LEVELS - 1).astype(np.int8)


def level_mask(allowed_levels: np.ndarray) -> np.ndarray:
    """Boolean (n_states, N_ACTIONS, N_LEVELS): level l is allowed iff l <= kappa(s, a)."""
    return np.arange(N_LEVELS)[None, None, :] <= allowed_levels[:, :, None]


def update_allowed_levels(
    allowed_levels: np.ndarray,
    flagged: np.ndarray,
    feedback: np.ndarray,
    q_values: np.ndarray,
    rng: np.random.Generator,
    settings: KappaUpdate = KappaUpdate(),
) -> np.ndarray:
    """One gated kappa update after an episode; returns the new kappa (the input is not changed).

    For each obstacle state-action the candidates are kappa - 1, kappa and kappa + 1. Level 3 needs
    ``feedback[..., 1] >= raise_gate`` (and is withdrawn when the estimate falls below it); level 0
    alone needs ``feedback[..., 0] <= lower_gate``. Among the admissible candidates the one with the
    least Q(s, (a, l)) is preferred, and kappa moves to it with probability ``persistence``.

    Args:
        allowed_levels: kappa, shape (n_states, N_ACTIONS).
        flagged: obstacle state-actions, shape (n_states, N_ACTIONS).
        feedback: what the gates compare, shape (n_states, N_ACTIONS, 2): ``[..., 0]`` the learned
            P(approve | level 1) the lowering gate reads, ``[..., 1]`` the learned P(no override | level 2)
            the raising gate reads (point estimates, or credible bounds: see :mod:`multicas.exploration`).
        q_values: Q(s, (a, l)) for every level regardless of kappa, shape (n_states, N_ACTIONS, N_LEVELS).
        rng: the robot's generator.
        settings: gates and persistence.
    """
    new = allowed_levels.copy()
    states, actions = np.nonzero(flagged)
    if states.size == 0:
        return new
    current = allowed_levels[states, actions].astype(np.int64)
    p_approve = feedback[states, actions, 0]
    p_no_override = feedback[states, actions, 1]
    q = q_values[states, actions, :]
    candidates = current[:, None] + np.array([-1, 0, 1])[None, :]
    ok = (candidates >= 0) & (candidates < N_LEVELS)
    ok &= ~((candidates == N_LEVELS - 1) & (p_no_override < settings.raise_gate)[:, None])
    ok &= ~((candidates == 0) & (p_approve > settings.lower_gate)[:, None])
    clipped = np.clip(candidates, 0, N_LEVELS - 1)
    cand_q = np.where(ok, np.take_along_axis(q, clipped, axis=1), np.inf)
    preferred = clipped[np.arange(len(states)), np.argmin(cand_q, axis=1)]
    # If nothing is admissible (cannot happen with one free step, kept for safety) stay put.
    preferred = np.where(np.isfinite(cand_q).any(axis=1), preferred, current)
    forced = (current == N_LEVELS - 1) & (p_no_override < settings.raise_gate)
    move = (preferred != current) & (forced | (rng.random(len(states)) < settings.persistence))
    new[states[move], actions[move]] = preferred[move]
    return new


__all__ = [
    "CostModel",
    "KappaUpdate",
    "initial_allowed_levels",
    "level_mask",
    "update_allowed_levels",
]
