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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from multicas.agent import CASAgent, format_features
from multicas.autonomy import CostModel, initial_allowed_levels, level_mask
from multicas.campus import Campus
from multicas.cas import Plan, build_cas, plan
from multicas.competence import (
    Competence,
    PlanPolicy,
    executed_policy,
    level_optimality,
    obstacle_level_optimality,
    policy_regret,
    policy_values,
    truth_allowed,
)
from multicas.domain import DomainModel, build_domain, normalise_features
from multicas.errors import ConfigError
from multicas.feedback import feedback_array
from multicas.runtime.outputs import MetricsRow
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


#: What a robot's start of an episode reports when it could not be scored (the robot's process is gone).
UNKNOWN_SCORES = PlanScores(float("nan"), float("nan"), float("nan"), float("nan"))


@dataclass(frozen=True, slots=True)
class EpisodeStart:
    """A robot at the start of an episode: its task, its active features, its plan's scores and V(s0).

    ``task_regret`` is the mean regret over every task (at checkpoints; NaN otherwise).
    """

    scores: PlanScores
    expected_cost: float
    features: str
    start: str
    goal: str
    task_regret: float = float("nan")


class Evaluator:
    """Scores robots' plans against the truth of an operator pool on the campus's complete model."""

    def __init__(self, campus: Campus, pool: OperatorPool, costs: CostModel) -> None:
        self.campus = campus
        self.complete = complete_model(campus)
        self.truth = TrueFeedback(pool, self.complete)
        self.costs = costs
        self._obstacle_actions = self.complete.obstacle_action[self.complete.obstacle_states]
        self._projections: dict[tuple[tuple[str, tuple[str, ...]], ...], tuple[np.ndarray, int]] = {}
        self._initial = build_domain(campus)
        self._baseline_values: dict[
            tuple[str, bytes, tuple[int, int]], tuple[Plan, np.ndarray, tuple[float, float]]
        ] = {}

    def projection(self, domain: DomainModel) -> np.ndarray:
        """Complete state -> state of ``domain`` (one per feature set, shared with :meth:`projection_for`)."""
        return self._projection(domain.active, domain)[0]

    def projection_for(self, policy: PlanPolicy) -> np.ndarray:
        """Complete state -> state of the model ``policy`` is a plan on (built once per feature set).

        Raises:
            ConfigError: features the campus does not have, or a policy of another size than their model.
        """
        projection, n_states = self._projection(policy.active)
        if not policy.action.size == policy.level.size == policy.obstacle_level.size == n_states:
            raise ConfigError(f"a plan of {policy.action.size} states on a model of {n_states}")
        return projection

    def _projection(
        self, active: Mapping[str, tuple[str, ...]], domain: DomainModel | None = None
    ) -> tuple[np.ndarray, int]:
        """The projection onto the model of ``active`` (``domain``, if built already) and its state count."""
        normalised = normalise_features(self.campus, active)  # one entry per feature set the campus has
        key = tuple(sorted(normalised.items()))
        cached = self._projections.get(key)
        if cached is None:
            model = build_domain(self.campus, normalised) if domain is None else domain
            cached = self._projections[key] = (model.project(self.complete), model.n_states)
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
        proj: np.ndarray,
        robot_plan: Plan | PlanPolicy,
        values: np.ndarray,
        start: int,
        visited: set[int],
        plan_scores: tuple[float, float] | None = None,
    ) -> PlanScores:
        """``plan_scores``: the plan's obstacle and all-state level-optimality if known (they depend on the
        truth and the plan only)."""
        obstacle = set(truth.obstacle_states.tolist())
        seen = np.array(sorted(visited & obstacle), dtype=np.int64)
        obstacle_lo, all_lo = self._plan_scores(truth, proj, robot_plan) if plan_scores is None else plan_scores
        return PlanScores(
            regret=float(policy_regret(truth, values, np.array([start]))[0]),
            obstacle=obstacle_lo,
            all_states=all_lo,
            visited=level_optimality(truth, proj, robot_plan, seen) if seen.size else float("nan"),
        )

    def _plan_scores(self, truth: Competence, proj: np.ndarray, robot_plan: Plan | PlanPolicy) -> tuple[float, float]:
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
        return self.score_policy(agent.index, goal, agent.policy(agent.current_plan), start, visited)

    def score_policy(
        self, robot: int, goal: tuple[int, int], policy: PlanPolicy, start: int, visited: set[int]
    ) -> PlanScores:
        """Score robot ``robot``'s plan ``policy`` towards ``goal`` from complete state ``start``.

        Raises:
            ConfigError: a policy :meth:`projection_for` refuses.
        """
        truth = self.competence(robot, goal)
        proj = self.projection_for(policy)
        action, level = executed_policy(proj, policy)
        # Only V(start) is scored: the solve is on the states the plan can reach from it.
        values = policy_values(truth, action, level, self.costs, only_from=np.array([start]))
        return self._score(truth, proj, policy, values, start, visited)

    def score_baseline(self, name: str, robot: int, goal: tuple[int, int], start: int, visited: set[int]) -> PlanScores:
        """Score a never-learning baseline (:data:`BASELINES`) on the same task."""
        baseline, values, plan_scores = self._baseline(name, robot, goal)
        truth = self.competence(robot, goal)
        return self._score(truth, self.projection(self._initial), baseline, values, start, visited, plan_scores)

    def _baseline(self, name: str, robot: int, goal: tuple[int, int]) -> tuple[Plan, np.ndarray, tuple[float, float]]:
        """A baseline's plan towards ``goal``, its values under robot ``robot``'s truth and its level-optimality."""
        # Robots answered by the same mixture of operators share a truth, so they share the baseline's values.
        key = (name, self.truth.weights(robot).tobytes(), goal)
        cached = self._baseline_values.get(key)
        if cached is None:
            truth = self.competence(robot, goal)
            baseline = self._baseline_plan(name, goal)
            proj = self.projection(self._initial)
            action, level = executed_policy(proj, baseline)
            values = policy_values(truth, action, level, self.costs)
            cached = self._baseline_values[key] = (baseline, values, self._plan_scores(truth, proj, baseline))
        return cached

    def warm(self, robots: Sequence[int]) -> None:
        """Solve the truth (chi) and the baselines' values towards every office for the operator mixtures of
        ``robots``, ahead of the starts that will read them (the world does this while its agent processes
        start up: results are the same, they are only computed earlier). Not thread-safe: nothing else may
        use this evaluator meanwhile."""
        mixtures = {self.truth.weights(robot).tobytes(): robot for robot in robots}
        for robot in mixtures.values():
            for goal in self.campus.offices.values():
                for name in BASELINES:
                    self._baseline(name, robot, goal)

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
        if learner != "oracle":
            freeze_learner(agent, learner)
        else:
            complete = self.complete
            feedback = self.truth.feedback(self.truth.weights(agent.index))
            allowed = truth_allowed(complete.flagged, feedback)
            kappa = np.where(allowed[..., N_LEVELS - 1], N_LEVELS - 1, N_LEVELS - 2).astype(np.int8)
            agent.freeze(domain=complete, feedback=feedback, allowed_levels=kappa)

    def task_regret(self, agent: CASAgent) -> float:
        """Mean policy regret over every (start, goal) office pair, contexts weighted alike (a checkpoint)."""
        return self.task_regret_of(agent.index, office_policies(agent))

    def task_regret_of(self, robot: int, policies: Mapping[tuple[int, int], PlanPolicy]) -> float:
        """:meth:`task_regret` of robot ``robot`` from its plan towards every office (``policies``, by goal).

        Raises:
            ConfigError: an office without a plan (or a plan :meth:`projection_for` refuses).
        """
        regrets: list[np.ndarray] = []
        offices = list(self.campus.offices.values())
        missing = [goal for goal in offices if goal not in policies]
        if missing:
            raise ConfigError(f"no plan towards the office at {missing[0]} ({len(missing)} missing)")
        for goal in offices:
            truth = self.competence(robot, goal)
            policy = policies[goal]
            action, level = executed_policy(self.projection_for(policy), policy)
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

    def start(
        self,
        episode: int,
        name: str,
        robot: int,
        goal: tuple[int, int],
        here: int,
        visited: set[int],
        task: tuple[str, str],
        got: PlanReport | None,
    ) -> tuple[EpisodeStart, list[MetricsRow]]:
        """A robot's start of ``episode`` scored from its plan (``got``; None: it could not say, its scores are
        NaN), and the never-learning baselines' rows on the same task."""
        if got is None:
            begun = EpisodeStart(UNKNOWN_SCORES, float("nan"), "", task[0], task[1])
        else:
            tasks = float("nan") if got.tasks is None else self.task_regret_of(robot, got.tasks)
            begun = EpisodeStart(
                scores=self.score_policy(robot, goal, got.policy, here, visited),
                expected_cost=got.expected_cost,
                features=got.features,
                start=task[0],
                goal=task[1],
                task_regret=tasks,
            )
        rows = [
            baseline_row(episode, name, baseline, self.score_baseline(baseline, robot, goal, here, visited))
            for baseline in BASELINES
        ]
        return begun, rows


def freeze_learner(agent: CASAgent, learner: str) -> None:
    """Freeze ``agent`` into the never-learning ``learner`` that needs no truth (``level0``, ``initial``);
    ``cas`` leaves it learning; the oracle needs the truth (:meth:`Evaluator.make_baseline`).

    Raises:
        ConfigError: an unknown learner, or ``oracle``.
    """
    if learner == "initial":
        agent.freeze()
    elif learner == "level0":
        kappa = agent.allowed_levels.copy()
        kappa[agent.domain.flagged] = 0
        agent.freeze(allowed_levels=kappa)
    elif learner != "cas":
        raise ConfigError(f"unknown learner {learner!r}" + (" (it needs the truth)" if learner == "oracle" else ""))


@dataclass(frozen=True, slots=True)
class PlanReport:
    """What a robot says of its start (to be scored): its plan's policy, V(s0), its features, and at a
    checkpoint its plan towards every office (by goal)."""

    policy: PlanPolicy
    expected_cost: float
    features: str
    tasks: Mapping[tuple[int, int], PlanPolicy] | None = None


def office_policies(agent: CASAgent) -> dict[tuple[int, int], PlanPolicy]:
    """The plan ``agent`` would start towards each office with, by goal (nothing in the agent changes)."""
    return {goal: agent.policy(agent.plan_for(goal)) for goal in agent.campus.offices.values()}


def plan_report(agent: CASAgent, checkpoint: bool) -> PlanReport:
    """What ``agent`` says of the start it just made (:meth:`CASAgent.begin_episode` first)."""
    if agent.current_plan is None:
        raise ConfigError(f"{agent.name}: a start report needs a plan (call begin_episode first)")
    return PlanReport(
        agent.policy(agent.current_plan),
        agent.stats.expected_cost,
        format_features(agent.active),
        office_policies(agent) if checkpoint else None,
    )


def baseline_row(episode: int, robot: str, baseline: str, scores: PlanScores) -> MetricsRow:
    """The ``baselines.csv`` row of a never-learning baseline on a robot's task."""
    return {
        "episode": episode,
        "robot": robot,
        "baseline": baseline,
        "policy_regret": scores.regret,
        "level_optimality_obstacle": scores.obstacle,
        "level_optimality_all": scores.all_states,
    }
