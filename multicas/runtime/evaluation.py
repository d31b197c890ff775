"""Truth-side metrics of a run: how the robots' plans compare with the operators' true competence.

This is the runtime side of the honesty boundary: it reads the operators' true rules (through
:mod:`operators.truth`) to *measure*, and its numbers go to the metrics only; nothing it computes is
handed back to an agent.

Every robot-episode is scored at its start, on the plan the robot starts with:

* ``policy_regret``: what that plan costs from the episode's start under the true feedback, relative to
  the optimum (:func:`multicas.competence.policy_values`); 0 for a robot that knows its competence;
* ``level_optimality_obstacle``: at every closed door and crosswalk state whose heading can occur, whether
  the level the robot would use for the obstacle action is chi;
* the paper's level-optimality over all obstacle states and over the visited ones (kept for comparison:
  it scores the level of whatever action the plan picks, and moves and waits are always competent, so
  a robot that routes around every obstacle or hands them all to the human scores well on it).

The never-learning baselines are scored on the same tasks: *level 0* (every obstacle handed to the
human) and *initial* (the initial kappa and the uniform prior, never updated); the oracle (chi itself)
has regret 0 and level-optimality 1 by construction.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from multicas.agent import CASAgent
from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus
from multicas.cas import Plan, build_cas, plan
from multicas.competence import (
    Competence,
    executed_policy,
    level_optimality,
    obstacle_level_optimality,
    policy_regret,
    policy_values,
    truth_allowed,
)
from multicas.domain import DomainModel, build_domain
from multicas.errors import ConfigError
from multicas.feedback import feedback_array
from multicas.types import N_LEVELS, Pose
from operators.pool import OperatorPool
from operators.truth import TrueFeedback, complete_model

#: The never-learning baselines scored next to every robot (the oracle is regret 0, LO 1 by definition).
BASELINES: tuple[str, ...] = ("level0", "initial")


@dataclass(frozen=True, slots=True)
class PlanScores:
    """A plan scored against the truth (see the module docstring)."""

    regret: float
    obstacle: float
    all_states: float
    visited: float


class Evaluator:
    """Scores robots' plans against the truth of an operator pool on the campus's complete model."""

    def __init__(self, campus: Campus, pool: OperatorPool, costs: CostModel) -> None:
        self.campus = campus
        self.complete = complete_model(campus)
        self.truth = TrueFeedback(pool, self.complete)
        self.costs = costs
        self._obstacle_actions = self.complete.obstacle_action[self.complete.obstacle_states]
        self._projections: weakref.WeakKeyDictionary[DomainModel, np.ndarray] = weakref.WeakKeyDictionary()
        self._initial = build_domain(campus)
        self._baseline_values: dict[
            tuple[str, bytes, tuple[int, int]], tuple[Plan, np.ndarray, tuple[float, float]]
        ] = {}

    def projection(self, domain: DomainModel) -> np.ndarray:
        """Complete state -> state of ``domain`` (kept while the domain lives)."""
        cached = self._projections.get(domain)
        if cached is None:
            cached = self._projections[domain] = domain.project(self.complete)
        return cached

    def complete_state(self, pose: Pose, globals_: dict[str, str]) -> int:
        """The complete-model state of a world pose."""
        row, col, heading, dyn = pose
        return self.complete.state_at(row, col, heading, dyn, globals_)

    def competence(self, robot: int, goal: tuple[int, int]) -> Competence:
        """chi of ``robot`` (its operators' truth) for ``goal``."""
        return self.truth.competence(robot, goal, self.costs)

    def _score(
        self,
        truth: Competence,
        domain: DomainModel,
        robot_plan: Plan,
        values: np.ndarray,
        start: int,
        visited: set[int],
        plan_scores: tuple[float, float] | None = None,
    ) -> PlanScores:
        """``plan_scores``: the plan's obstacle and all-state level-optimality if known (they depend on the
        truth and the plan only)."""
        proj = self.projection(domain)
        obstacle = set(truth.obstacle_states.tolist())
        seen = np.array(sorted(visited & obstacle), dtype=np.int64)
        obstacle_lo, all_lo = self._plan_scores(truth, proj, robot_plan) if plan_scores is None else plan_scores
        return PlanScores(
            regret=float(policy_regret(truth, values, np.array([start]))[0]),
            obstacle=obstacle_lo,
            all_states=all_lo,
            visited=level_optimality(truth, proj, robot_plan, seen) if seen.size else float("nan"),
        )

    def _plan_scores(self, truth: Competence, proj: np.ndarray, robot_plan: Plan) -> tuple[float, float]:
        """The plan's level-optimality at the obstacle actions and over all obstacle states."""
        return (
            obstacle_level_optimality(truth, proj, robot_plan, self._obstacle_actions, self.complete.heading_occurs),
            level_optimality(truth, proj, robot_plan),
        )

    def score(self, agent: CASAgent, goal: tuple[int, int], start: int, visited: set[int]) -> PlanScores:
        """Score the agent's current plan (the one it starts an episode with) from complete state ``start``.

        Raises:
            ConfigError: the agent has no plan yet.
        """
        if agent.current_plan is None:
            raise ConfigError(f"{agent.name}: scoring needs a plan (call begin_episode first)")
        truth = self.competence(agent.index, goal)
        action, level = executed_policy(self.projection(agent.domain), agent.current_plan)
        # Only V(start) is scored: the solve is on the states the plan can reach from it.
        values = policy_values(truth, action, level, self.costs, only_from=np.array([start]))
        return self._score(truth, agent.domain, agent.current_plan, values, start, visited)

    def score_baseline(self, name: str, robot: int, goal: tuple[int, int], start: int, visited: set[int]) -> PlanScores:
        """Score a never-learning baseline (:data:`BASELINES`) on the same task."""
        truth = self.competence(robot, goal)
        # Robots answered by the same mixture of operators share a truth, so they share the baseline's values.
        key = (name, self.truth.weights(robot).tobytes(), goal)
        cached = self._baseline_values.get(key)
        if cached is None:
            baseline = self._baseline_plan(name, goal)
            proj = self.projection(self._initial)
            action, level = executed_policy(proj, baseline)
            values = policy_values(truth, action, level, self.costs)
            cached = self._baseline_values[key] = (baseline, values, self._plan_scores(truth, proj, baseline))
        return self._score(truth, self._initial, cached[0], cached[1], start, visited, cached[2])

    def _baseline_plan(self, name: str, goal: tuple[int, int]) -> Plan:
        domain = self._initial
        kappa = initial_allowed_levels(domain.flagged)
        if name == "level0":
            kappa[domain.flagged] = 0
        elif name != "initial":
            raise ConfigError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})")
        goals = domain.goal_states(*goal)
        ssp = build_cas(domain, feedback_array(domain, {}), level_mask(kappa), goals, int(goals[0]), self.costs)
        return plan(ssp)

    def make_baseline(self, agent: CASAgent, learner: str) -> None:
        """Freeze ``agent`` into the never-learning ``learner`` (``level0``, ``initial``, ``oracle``); ``cas``
        leaves it learning. The oracle is handed the truth here, on the runtime side of the honesty boundary.
        """
        if learner == "cas":
            return
        if learner == "initial":
            agent.freeze()
        elif learner == "level0":
            kappa = agent.allowed_levels.copy()
            kappa[agent.domain.flagged] = 0
            agent.freeze(allowed_levels=kappa)
        elif learner == "oracle":
            complete = self.complete
            feedback = self.truth.feedback(self.truth.weights(agent.index))
            allowed = truth_allowed(complete.flagged, feedback)
            kappa = np.where(allowed[..., N_LEVELS - 1], N_LEVELS - 1, N_LEVELS - 2).astype(np.int8)
            agent.freeze(domain=complete, feedback=feedback, allowed_levels=kappa)
        else:
            raise ConfigError(f"unknown learner {learner!r}")

    def task_regret(self, agent: CASAgent) -> float:
        """Mean policy regret over every (start, goal) office pair, contexts weighted alike (a checkpoint)."""
        regrets: list[np.ndarray] = []
        offices = list(self.campus.offices.values())
        for goal in offices:
            truth = self.competence(agent.index, goal)
            robot_plan = agent.plan_for(goal)
            action, level = executed_policy(self.projection(agent.domain), robot_plan)
            values = policy_values(truth, action, level, self.costs)
            starts = np.array(
                [
                    self.complete.cell_state(*office, ctx)
                    for office in offices
                    if office != goal
                    for ctx in self.complete.contexts
                ],
                dtype=np.int64,
            )
            regrets.append(policy_regret(truth, values, starts))
        return float(np.mean(np.concatenate(regrets)))
