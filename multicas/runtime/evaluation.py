"""Truth-side metrics of a run: how the robots' plans compare with the operators' true competence.

This is the runtime side of the honesty boundary: it reads the operators' true rules (through
:mod:`operators.truth`) to *measure*, and its numbers go to the metrics only; nothing it computes is
handed back to an agent.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from multicas.agent import CASAgent
from multicas.autonomy import CostModel
from multicas.campus import Campus
from multicas.competence import level_optimality, obstacle_level_optimality
from multicas.domain import DomainModel
from multicas.errors import ConfigError
from multicas.types import Pose
from operators.pool import OperatorPool
from operators.truth import TrueFeedback, complete_model


@dataclass(frozen=True, slots=True)
class PlanScores:
    """Level-optimality of a robot's plan: over all obstacle states, visited ones, and of the obstacle action."""

    all_states: float
    visited: float
    obstacle_action: float


class Evaluator:
    """Scores robots' plans against the truth of an operator pool on the campus's complete model."""

    def __init__(self, campus: Campus, pool: OperatorPool, costs: CostModel) -> None:
        self.complete = complete_model(campus)
        self.truth = TrueFeedback(pool, self.complete)
        self.costs = costs
        self._projections: weakref.WeakKeyDictionary[DomainModel, np.ndarray] = weakref.WeakKeyDictionary()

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

    def score(self, agent: CASAgent, goal: tuple[int, int], visited: set[int]) -> PlanScores:
        """Score the agent's current plan (the one it starts an episode with) for ``goal``.

        Raises:
            ConfigError: the agent has no plan yet.
        """
        truth = self.truth.competence(agent.index, goal, self.costs)
        if agent.current_plan is None:
            raise ConfigError(f"{agent.name}: level-optimality needs a plan (call begin_episode first)")
        proj = self.projection(agent.domain)
        lo_all = level_optimality(truth, proj, agent.current_plan)
        obstacle = set(truth.obstacle_states.tolist())
        seen = np.array(sorted(visited & obstacle), dtype=np.int64)
        lo_visited = level_optimality(truth, proj, agent.current_plan, seen) if seen.size else float("nan")
        actions = self.complete.obstacle_action[truth.obstacle_states]
        lo_action = obstacle_level_optimality(truth, proj, agent.current_plan, actions)
        return PlanScores(all_states=lo_all, visited=lo_visited, obstacle_action=lo_action)
