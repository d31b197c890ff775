"""The truth side of a CAS: the true competence chi and how close a robot's plan comes to it.

The competence chi (Basich et al. 2020) gives each state-action its optimal level of autonomy under
the humans' TRUE feedback profile. :func:`competence` reads it from Q of the CAS of the complete model
planned under the true feedback, over the levels :func:`truth_allowed` permits. A robot's plan is
*level-optimal* in a state where it acts at chi (:func:`level_optimality`);
:func:`obstacle_level_optimality` asks the same of the obstacle action of every obstacle state,
whichever action the plan picks there. :func:`policy_values` and :func:`policy_regret` price what a
robot's plan costs under the truth. These only measure; the learning code never reads them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from multicas.autonomy import CostModel
from multicas.cas import CASModel, Plan, all_level_q, build_cas, plan
from multicas.domain import DomainModel
from multicas.ssp import policy_values as ssp_policy_values
from multicas.types import N_LEVELS


def truth_allowed(flagged: np.ndarray, true_feedback: np.ndarray, raise_gate: float = 0.95) -> np.ndarray:
    """The levels the truth may use: 0-2 everywhere, 3 where the human would not override (>= raise_gate).

    Under Eq. (1) an unsupervised action has no consequence in the model, so without a gate level 3
    would always look best; the truth uses the same gate as the kappa update, applied to the TRUE
    feedback distribution. Unflagged state-actions allow every level.
    """
    allowed = np.ones((*flagged.shape, N_LEVELS), dtype=bool)
    allowed[..., N_LEVELS - 1] = ~flagged | (true_feedback[..., 1] >= raise_gate)
    return allowed


@dataclass(frozen=True, slots=True)
class Competence:
    """The true competence chi for one goal: Q under the true feedback and the truth's levels.

    Attributes:
        q: (n_complete_states, N_ACTIONS, N_LEVELS), inf where the truth forbids a level.
        obstacle_states: complete-model obstacle state numbers.
        values: V* per complete state (the optimal expected cost to the goal under the truth).
        model: the CAS of the complete model under the true feedback (every row, whatever is allowed).
        true_feedback: the true lambda it was built with, (n_complete_states, N_ACTIONS, 2).
        flagged: the obstacle state-actions, (n_complete_states, N_ACTIONS).
        raise_gate: the truth allows level 3 where the true P(no override) is at least this.
    """

    q: np.ndarray
    obstacle_states: np.ndarray
    values: np.ndarray
    model: CASModel
    true_feedback: np.ndarray
    flagged: np.ndarray
    raise_gate: float

    def best_level(self) -> np.ndarray:
        """chi(s, a): the least-cost level per (state, action)."""
        return np.argmin(self.q, axis=2)

    def level_optimal(self, states: np.ndarray, actions: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """Whether (a, l) is at the competence level of ``states`` (ties within 1e-9 count as optimal)."""
        q = self.q[states, actions, :]
        chosen = q[np.arange(len(states)), levels]
        return np.isfinite(chosen) & (chosen <= q.min(axis=1) + 1e-9)


def competence(
    complete: DomainModel,
    true_feedback: np.ndarray,
    goals: np.ndarray,
    start: int,
    costs: CostModel = CostModel(),
    raise_gate: float = 0.95,
) -> Competence:
    """Solve the CAS of the complete model under the TRUE feedback and return chi (via its Q)."""
    allowed = truth_allowed(complete.flagged, true_feedback, raise_gate)
    ssp = build_cas(complete, true_feedback, allowed, goals, start, costs)
    values = plan(ssp).values
    q = np.where(allowed, all_level_q(ssp, values), np.inf)
    return Competence(
        q=q,
        obstacle_states=complete.obstacle_states,
        values=values,
        model=ssp,
        true_feedback=true_feedback,
        flagged=complete.flagged,
        raise_gate=raise_gate,
    )


@dataclass(frozen=True, slots=True)
class PlanPolicy:
    """What the truth-side scores read of a robot's plan, per state of the robot's own model: the action and
    level it takes, and the level it would use for that state's obstacle action (-1 where the state has
    none, or no level of it is allowed or possible). ``active`` names the model (its features), so a
    process that holds no agent (the world of agent processes) can score a plan it was sent.
    """

    active: Mapping[str, tuple[str, ...]]
    action: np.ndarray
    level: np.ndarray
    obstacle_level: np.ndarray

    @classmethod
    def of(cls, robot_plan: Plan, domain: DomainModel) -> PlanPolicy:
        """The policy of ``robot_plan``, a plan on ``domain``."""
        obstacle = domain.obstacle_action
        levels = _least_levels(robot_plan, np.arange(domain.n_states), np.maximum(obstacle, 0))
        levels[obstacle < 0] = -1
        return cls(dict(domain.active), robot_plan.action.astype(np.int64), robot_plan.level.astype(np.int64), levels)


def least_q_levels(q: np.ndarray) -> np.ndarray:
    """Per row of ``q`` (Q at every level, inf where a level is not allowed): the least-Q level, -1 where no
    level is finite."""
    return np.where(np.isfinite(q.min(axis=1)), np.argmin(q, axis=1), -1)


def _least_levels(robot_plan: Plan, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The least-Q level of ``actions`` in ``states`` of ``robot_plan``, -1 where no level is finite."""
    return least_q_levels(robot_plan.q[states, actions, :])


def _obstacle_levels(robot_plan: Plan | PlanPolicy, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The level ``robot_plan`` would use for ``actions`` (the obstacle actions of its ``states``), -1 where
    none is possible."""
    if isinstance(robot_plan, PlanPolicy):
        return robot_plan.obstacle_level[states]
    return _least_levels(robot_plan, states, actions)


def level_optimality(
    truth: Competence, projection: np.ndarray, robot_plan: Plan | PlanPolicy, states: np.ndarray | None = None
) -> float:
    """Share of complete obstacle states (or of ``states``) where the robot's plan acts at its competence.

    Args:
        truth: the competence on the complete model.
        projection: complete state -> robot state (:meth:`DomainModel.project`).
        robot_plan: the robot's current plan on its own model.
        states: complete state numbers to score (all obstacle states by default).
    """
    states = truth.obstacle_states if states is None else np.asarray(states, dtype=np.int64)
    if states.size == 0:
        return float("nan")
    robot_states = projection[states]
    ok = truth.level_optimal(states, robot_plan.action[robot_states], robot_plan.level[robot_states])
    return float(ok.mean())


def obstacle_level_hits(
    truth: Competence,
    projection: np.ndarray,
    robot_plan: Plan | PlanPolicy,
    obstacle_actions: np.ndarray,
    occurs: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The obstacle states :func:`obstacle_level_optimality` scores, their obstacle actions, the level the
    robot's plan would use for that action (-1: none possible), and whether it is chi there (same arguments)."""
    # Only where the obstacle action can be taken at all (crossing into a wall is a no-op: Q inf at every level).
    meaningful = np.isfinite(truth.q[truth.obstacle_states, obstacle_actions, :].min(axis=1))
    if occurs is not None:
        meaningful &= occurs[truth.obstacle_states]
    states, actions = truth.obstacle_states[meaningful], obstacle_actions[meaningful]
    levels = _obstacle_levels(robot_plan, projection[states], actions)
    return states, actions, levels, truth.level_optimal(states, actions, np.maximum(levels, 0)) & (levels >= 0)


def obstacle_level_optimality(
    truth: Competence,
    projection: np.ndarray,
    robot_plan: Plan | PlanPolicy,
    obstacle_actions: np.ndarray,
    occurs: np.ndarray | None = None,
) -> float:
    """Share of obstacle states where the level the robot would use FOR THE OBSTACLE ACTION is its competence.

    :func:`level_optimality` (the paper's definition) scores the action the policy picks, so a robot that
    routes around a door it has learned to hand to the human scores as level-optimal there (level 3 is the
    competence of a move). This variant asks, at every closed door and crosswalk, which level the robot
    would use for ``open`` / ``cross`` and compares it with chi; it measures what the robot knows about its
    competence, independently of the route it takes. Of a :class:`~multicas.cas.Plan` that is the least-Q
    allowed level; of a learning robot's :class:`PlanPolicy` the level the robot reports
    (:meth:`multicas.agent.CASAgent.policy`: its exploration bonus counts only where it acts on it). States
    in which the obstacle action is physically impossible (a heading facing a wall) are left out.

    Args:
        truth: the competence on the complete model.
        projection: complete state -> robot state.
        robot_plan: the robot's current plan.
        obstacle_actions: the obstacle action of each of ``truth.obstacle_states`` (complete model).
        occurs: per complete state, whether a robot can be in it (:attr:`DomainModel.heading_occurs`);
            states that cannot occur are left out too (half of the obstacle states have a heading out of
            a wall). None keeps every state.
    """
    *_, ok = obstacle_level_hits(truth, projection, robot_plan, obstacle_actions, occurs)
    return float(ok.mean()) if ok.size else float("nan")


# -- what the robot's policy costs under the truth ----------------------------------------------------


def executed_policy(projection: np.ndarray, robot_plan: Plan | PlanPolicy) -> tuple[np.ndarray, np.ndarray]:
    """The (action, level) a robot's plan takes in every complete state (through ``projection``)."""
    return robot_plan.action[projection], robot_plan.level[projection]


def policy_values(
    truth: Competence, action: np.ndarray, level: np.ndarray, costs: CostModel, *, only_from: np.ndarray | None = None
) -> np.ndarray:
    """V of a policy (one action and level per complete state) under the TRUE feedback, from every state.

    The policy is evaluated in the CAS of Eq. (1) with the true lambda, as the robot plans it (a level-1
    request that is refused stays and is asked again: the model both the robot and chi are defined in;
    within an episode the agent also stops asking after a refusal, which this value does not credit). One
    subtlety of Eq. (1): acting alone (level 3) has no feedback consequence, so acting alone where the
    human would have overridden would look free. Where the truth forbids level 3 (true P(no override)
    below the raising gate) a level-3 action is therefore charged ``costs.failure_cost`` times the
    probability that the human would have overridden: the failure the supervising human would have
    prevented, stated as a penalty because the world does not simulate it.

    ``only_from``: the states whose values are wanted (NaN for the states their policy never reaches), or
    None for every state (see :func:`multicas.ssp.policy_values`).
    """
    states = np.arange(truth.values.size)
    flagged = truth.flagged[states, action]
    p_no_override = truth.true_feedback[states, action, 1]
    unsafe = (level == N_LEVELS - 1) & flagged & (p_no_override < truth.raise_gate)
    charge = np.where(unsafe, (1.0 - p_no_override) * costs.failure_cost, 0.0)
    return ssp_policy_values(truth.model, action * N_LEVELS + level, charge, only_from=only_from)


def policy_regret(truth: Competence, values: np.ndarray, states: np.ndarray) -> np.ndarray:
    """``(V_policy - V*) / V*`` at ``states`` (complete state numbers); 0 at a goal, inf if it never arrives."""
    states = np.asarray(states, dtype=np.int64)
    best = truth.values[states]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = (values[states] - best) / best
    return np.where(best > 0, out, 0.0)
