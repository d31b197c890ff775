"""One robot's competence-aware agent: observe, plan, pick (action, level), learn from feedback.

The agent owns its CAS: the domain model over its active features, kappa (allowed levels), the
feedback profiles (one per obstacle action) and its plan. It learns only from the signals it received, or
with a fleet-wide competence (:mod:`multicas.fleet`) from the signals every robot of the fleet received,
and from feature updates a discovery service sends; it never sees an operator's rules.

Within an episode a disapproval (or an unanswered request) at (s, a) forbids levels 1-3 of that
state-action for the rest of the episode and triggers a warm-started replan, so the robot either
lets the human do it (level 0) or goes around (pyCAS did the same).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from multicas.autonomy import CostModel, KappaUpdate, initial_allowed_levels, level_mask, update_allowed_levels
from multicas.campus import GLOBAL, KINDS, Campus
from multicas.cas import CASModel, Plan, all_level_q, build_cas, pair_q, plan
from multicas.competence import PlanPolicy, least_q_levels
from multicas.domain import (
    DomainModel,
    build_domain,
    is_newer_update,
    kind_features,
    normalise_features,
    state_globals,
)
from multicas.errors import ConfigError
from multicas.exploration import ExploreSettings, FeedbackBelief, feedback_belief
from multicas.feedback import KIND_OF_ACTION, CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord
from multicas.fleet import FleetBeliefs
from multicas.types import N_ACTIONS, N_LEVELS, OBSTACLE_ACTION, AnswerStatus, Pose, Signal, StepInfo

log = logging.getLogger(__name__)

ProfileFactory = Callable[[], FeedbackProfile]


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentSettings:
    """How an agent plans and learns.

    Attributes:
        costs: the linear cost model (rho, mu, override cost).
        kappa: the gated kappa-update settings.
        explore: how the robot keeps asking where its answers are scarce (:mod:`multicas.exploration`).
        tolerance: value-iteration tolerance.
    """

    costs: CostModel = field(default_factory=CostModel)
    kappa: KappaUpdate = field(default_factory=KappaUpdate)
    explore: ExploreSettings = field(default_factory=ExploreSettings)
    tolerance: float = 1e-9

    def __post_init__(self) -> None:
        if not self.tolerance > 0:
            raise ConfigError(f"tolerance must be > 0, got {self.tolerance!r}")


@dataclass(slots=True)
class EpisodeStats:
    """What one agent did in one episode."""

    expected_cost: float = float("nan")
    incurred_cost: float = 0.0
    signals: int = 0
    steps: int = 0
    wait_steps: int = 0
    reached_goal: bool = False


def format_features(active: Mapping[str, tuple[str, ...]]) -> str:
    """``door:region+state;crosswalk:region+traffic;global:`` - the active features as one CSV-friendly string."""
    return ";".join(f"{kind}:{'+'.join(active.get(kind, ()))}" for kind in (*KINDS, GLOBAL))


class CASAgent:
    """A competence-aware robot (its own CAS over its own active features)."""

    def __init__(
        self,
        name: str,
        index: int,
        campus: Campus,
        *,
        profile_factory: ProfileFactory,
        rng: np.random.Generator,
        settings: AgentSettings | None = None,
        run: str = "",
        fleet: FleetBeliefs | None = None,
    ) -> None:
        self.name = name
        self.index = index
        self.campus = campus
        self.run = run
        self.settings = settings or AgentSettings()
        self.rng = rng
        self.profile_factory = profile_factory
        #: The fleet-wide lambda this robot plans with (``--competence shared``), or None: its own records.
        self.fleet = fleet
        self.log = FeedbackLog(campus)
        self.active = normalise_features(campus, campus.active)
        self.feature_version = 0
        self.signals_total = 0
        #: False for a frozen (baseline) robot: see :meth:`freeze`.
        self.learning = True
        self.domain: DomainModel = build_domain(campus, self.active)
        self.allowed_levels = initial_allowed_levels(self.domain.flagged)
        self.profiles: dict[str, FeedbackProfile] = {}
        self._counts: dict[str, CountsProfile] = {}
        self._fitted_rows: dict[str, int] = {}
        self._believe()
        self.episode = -1
        self.stats = EpisodeStats()
        self.goals = np.zeros(0, dtype=np.int64)
        self.current_plan: Plan | None = None
        self._ban = np.zeros((self.domain.n_states, N_ACTIONS, N_LEVELS), dtype=bool)
        self._last: tuple[int, int, int] | None = None
        #: Per goal cell, the values of the last plan towards it without bans (the next plan's warm start).
        self._goal_values: dict[tuple[int, int], np.ndarray] = {}
        self._goal: tuple[int, int] = (-1, -1)

    # ------------------------------------------------------------------ learning state
    def profile_features(self, action: str) -> tuple[str, ...]:
        """The active features the profile of ``action`` uses (:func:`~multicas.domain.kind_features`)."""
        kind = KIND_OF_ACTION[action]
        return kind_features(self.active, kind)

    def refit(self) -> bool:
        """Refit every profile whose data or features changed (with a fleet: take the fleet's profiles for
        this robot's features); returns True if anything changed."""
        if self.fleet is not None:
            return self._adopt_fleet(self.fleet)
        changed = False
        for action in OBSTACLE_ACTION.values():
            table = self.log.table(action)
            features = self.profile_features(action)
            profile = self.profiles.get(action)
            if len(table) == 0:
                continue
            if profile is not None and self._fitted_rows.get(action) == len(table) and profile.features == features:
                continue
            if profile is None:
                profile = self.profile_factory()
                self.profiles[action] = profile
            profile.fit(table, features)
            self._counts[action] = CountsProfile().fit(table, features)
            self._fitted_rows[action] = len(table)
            changed = True
        if changed:
            self._believe()
        return changed

    def _adopt_fleet(self, fleet: FleetBeliefs) -> bool:
        """Take the fleet's profiles for this robot's features (fitted there once for every robot)."""
        changed = False
        for action in OBSTACLE_ACTION.values():
            fitted = fleet.fitted(action, self.profile_features(action))
            if fitted is None or self._fitted_rows.get(action) == fitted.version:
                continue
            self.profiles[action] = fitted.profile
            self._counts[action] = fitted.counts
            self._fitted_rows[action] = fitted.version
            changed = True
        if changed:
            self._believe()
        return changed

    def _believe(self) -> None:
        """Recompute the belief about lambda from the profiles, and what planning and the gates use (with a
        fleet, computed once for every robot on the same features and profiles: :meth:`FleetCompetence.belief`)."""
        if self.fleet is None:
            self.belief, self.feedback = self._belief_now()
        else:
            explore = self.settings.explore
            self.belief, self.feedback = self.fleet.belief(
                self.domain, self.profiles, self._counts, explore, lambda: self._belief_now(shared=True)
            )

    def _belief_now(self, *, shared: bool = False) -> tuple[FeedbackBelief, np.ndarray]:
        """The belief and lambda as the planner uses it (the estimate, or optimistic where answers are scarce);
        ``shared`` arrays are made read-only."""
        belief = feedback_belief(self.domain, self.profiles, self._counts, self.settings.explore)
        planning = belief.for_planning(self.settings.explore)
        if shared:
            for array in (belief.mean, belief.lower, belief.upper, belief.answers, belief.hopeful, planning):
                array.flags.writeable = False
        return belief, planning

    def set_active_features(self, active: Mapping[str, tuple[str, ...]], version: int | None = None) -> bool:
        """Adopt a new active feature set; rebuild the states, carry kappa over, refit and forget the plan.

        Returns False (and does nothing) if the set is unchanged or not newer than the current version.
        """
        new_active = normalise_features(self.campus, active)
        if not self.learning or not is_newer_update(version, self.feature_version):
            return False
        if version is not None:
            self.feature_version = version
        if new_active == self.active:
            return False
        old_domain, old_kappa = self.domain, self.allowed_levels
        if not set(old_domain.globals) <= set(state_globals(self.campus, new_active)):
            raise ConfigError(f"{self.name}: a feature update may not remove global features")
        self.active = new_active
        self.domain = build_domain(self.campus, new_active)
        # Every new state refines exactly one old state (only globals add states): keep its learned kappa.
        self.allowed_levels = old_kappa[old_domain.project(self.domain)].copy()
        self._ban = np.zeros((self.domain.n_states, *self._ban.shape[1:]), dtype=bool)
        self._goal_values.clear()
        self._fitted_rows.clear()
        self._counts.clear()
        # A profile on a feature the update dropped (discovery undone) cannot be evaluated on the new states;
        # until refit (or the fleet) replaces it, that action is at the prior.
        for action in [a for a, p in self.profiles.items() if not set(p.features) <= set(self.profile_features(a))]:
            del self.profiles[action]
        self._believe()
        self.refit()
        self.current_plan = None
        log.info("%s: active features now %s", self.name, format_features(new_active))
        return True

    # ------------------------------------------------------------------ planning
    def _ssp(self, start: int, bans: bool = True) -> CASModel:
        allowed = level_mask(self.allowed_levels)
        if bans:
            allowed &= ~self._ban
        return build_cas(self.domain, self.feedback, allowed, self.goals, start, self.settings.costs)

    def plan_for(self, goal: tuple[int, int], feedback: np.ndarray | None = None) -> Plan:
        """The plan this robot would start an episode towards ``goal`` with (no bans; nothing is changed);
        ``feedback``: plan with this lambda instead of the planner's (its estimate ``belief.mean``, say)."""
        goals = self.domain.goal_states(*goal)
        lam = self.feedback if feedback is None else feedback
        ssp = build_cas(self.domain, lam, level_mask(self.allowed_levels), goals, int(goals[0]), self.settings.costs)
        return plan(ssp, tolerance=self.settings.tolerance)

    def replan(self, start: int, *, warm: bool = True) -> Plan:
        """Solve the CAS from scratch or warm-started from the current plan's values."""
        warm_start = self.current_plan.values if (warm and self.current_plan is not None) else None
        ssp = self._ssp(start)
        self.current_plan = plan(ssp, warm_start=warm_start, tolerance=self.settings.tolerance)
        return self.current_plan

    def state_of(self, pose: Pose, globals_: Mapping[str, str]) -> int:
        """The robot's model state for a world pose."""
        row, col, heading, dyn = pose
        return self.domain.state_at(row, col, heading, dyn, globals_)

    def begin_episode(self, episode: int, pose: Pose, goal: tuple[int, int], globals_: Mapping[str, str]) -> Plan:
        """Start an episode: set the goal, clear the bans, plan from scratch and record the expected cost."""
        self.episode = episode
        self.stats = EpisodeStats()
        self._ban[:] = False
        # The goal in every context: contexts never change within an episode, and a plan for all of them
        # is what level-optimality over all states (and a later feature update) needs.
        self.goals = self.domain.goal_states(*goal)
        self.globals = dict(globals_)
        start = self.state_of(pose, globals_)
        # Warm-started from the last plan towards the same goal (the same values up to the tolerance, in
        # a few sweeps instead of a path's length of them); from scratch the first time.
        self._goal = (int(goal[0]), int(goal[1]))
        warm_start = self._goal_values.get(self._goal)
        result = self.current_plan = plan(self._ssp(start), warm_start=warm_start, tolerance=self.settings.tolerance)
        self._goal_values[self._goal] = result.values
        self.stats.expected_cost = float(result.values[start])
        return result

    def act(self, pose: Pose) -> int:
        """The env action (domain action x 4 + level) the plan picks for ``pose``."""
        if self.current_plan is None:
            raise ConfigError(f"{self.name}: act() called before begin_episode()")
        s = self.state_of(pose, self.globals)
        a, lvl = int(self.current_plan.action[s]), int(self.current_plan.level[s])
        if self.learning and self.settings.explore.mode == "directed":
            a, lvl = self._directed(s, a, lvl)
        self._last = (s, a, lvl)
        return a * N_LEVELS + lvl

    def _asks(self, robot_plan: Plan, s: Any, o: Any) -> Any:
        """Whether directed asking (:mod:`multicas.exploration`) asks at state(s) ``s`` about obstacle action(s)
        ``o`` (ints or arrays), whatever the plan picks there: the context has fewer than ``until`` level-1
        answers, kappa is below level 3, level 1 is allowed and not refused this episode (Q is finite), and
        asking costs at most the margin (None: rho at level 1, the price of one question) times the robots
        the answer teaches more than the plan's best action."""
        explore = self.settings.explore
        margin = self.settings.costs.human_cost[1] if explore.ask_margin is None else explore.ask_margin
        scarce = (self.belief.answers[s, o, 0] < explore.until) & (self.allowed_levels[s, o] < N_LEVELS - 1)
        worth = robot_plan.q[s, o, 1] <= robot_plan.values[s] + margin * explore.shared_by
        return scarce & worth  # Q is inf at kappa 0 or where refused this episode

    def policy(self, robot_plan: Plan) -> PlanPolicy:
        """What the truth-side scores read of ``robot_plan``, a plan of this robot's made at the start of an
        episode (no bans): its actions and levels, and per state the level it would use for the obstacle
        action there:

        * where the plan takes the obstacle action, the plan's least-Q level of it;
        * where directed asking would ask (:meth:`act`), level 1;
        * elsewhere the least-Q allowed level under its estimate (``belief.mean``, not the optimistic lambda
          it plans with), with the plan's values for what follows.

        Optimism (:mod:`multicas.exploration`) makes a choice look as good as it plausibly is so that the
        robot tries it. On a choice the plan does not make it changes nothing the robot does (where the
        estimate's Q of that choice is not below V, V and the policy are those of a plan with optimism on
        the chosen pairs only), so the least-Q level under it would score the bonus, not what the robot
        believes: at a busy crosswalk it waits out, the hope of a few answers kept supervised crossing
        looking cheaper than handing over for good. A robot that does not learn (a baseline) or plans on
        its estimate is scored on its plan's least-Q levels alone.
        """
        base = PlanPolicy.of(robot_plan, self.domain)
        if not self.learning or self.feedback is self.belief.mean:
            return base
        obstacle = self.domain.obstacle_action
        states = np.flatnonzero(obstacle >= 0)
        actions = obstacle[states]
        levels = base.obstacle_level.copy()
        taken = robot_plan.action[states] == actions
        believed, its = states[~taken], actions[~taken]
        q = pair_q(self.domain, self.belief.mean, robot_plan.values, believed, its, self.settings.costs)
        q = np.where(level_mask(self.allowed_levels)[believed, its], q, np.inf)
        levels[believed] = least_q_levels(q)
        if self.settings.explore.mode == "directed":
            asked = ~(taken & (robot_plan.level[states] > 0)) & self._asks(robot_plan, states, actions)
            levels[states[asked]] = 1
        return PlanPolicy(base.active, base.action, base.level, levels)

    def _directed(self, s: int, a: int, lvl: int) -> tuple[int, int]:
        """Directed asking (:mod:`multicas.exploration`): the question to ask at ``s`` instead of ``(a, lvl)``."""
        o = int(self.domain.obstacle_action[s])
        if o < 0 or (o == a and lvl > 0):
            return a, lvl
        assert self.current_plan is not None
        return (o, 1) if self._asks(self.current_plan, s, o) else (a, lvl)

    def observe(self, info: StepInfo, reward: float) -> FeedbackRecord | None:
        """Take in the outcome of the last action; returns the feedback record it produced, if any."""
        self.stats.incurred_cost -= reward
        self.stats.steps += 1
        if info["waited"]:
            self.stats.wait_steps += 1
        if info["at_goal"]:
            self.stats.reached_goal = True
        if self._last is None:
            return None
        s, a, lvl = self._last
        status, signal = info["status"], info["signal"]
        answered = status is AnswerStatus.OK and lvl in (1, 2) and signal is not None
        record = None
        if answered:
            self.stats.signals += 1
            self.signals_total += 1
        # Only obstacle actions carry information about the human's rules (others are always approved).
        if answered and signal is not None and info["action"] in KIND_OF_ACTION:
            step = info["step"]
            record = FeedbackRecord(
                record_id=FeedbackRecord.new_id(self.run, self.name, self.episode, step),
                robot=self.name,
                operator=info["operator"] or "",
                episode=self.episode,
                step=step,
                action=info["action"],
                level=lvl,
                signal=signal,
                features=dict(info["features"]),
                run=self.run,
            )
            self.log.add(record)
        refused = (status is AnswerStatus.OK and signal == Signal.DISAPPROVE) or (status is not None and status.refuses)
        if refused and lvl > 0:
            self._ban[s, a, 1:] = True
            self.replan(s)
        return record

    def freeze(
        self,
        *,
        domain: DomainModel | None = None,
        feedback: np.ndarray | None = None,
        allowed_levels: np.ndarray | None = None,
    ) -> None:
        """Stop learning for good, keeping the given (or current) domain, lambda and kappa: a baseline robot.

        A frozen robot still acts, asks and counts its signals, but never refits, never moves kappa and
        ignores feature updates. The runtime uses it for the never-learning baselines (and, handed the
        truth by the runtime, for the oracle); the learning code itself never reads the truth.

        Raises:
            ConfigError: arrays whose shapes do not fit the domain.
        """
        if domain is not None:
            self.domain = domain
            self._ban = np.zeros((domain.n_states, N_ACTIONS, N_LEVELS), dtype=bool)
            self._goal_values.clear()
        shape = (self.domain.n_states, N_ACTIONS)
        if feedback is not None:
            if feedback.shape != (*shape, 2):
                raise ConfigError(f"{self.name}: frozen feedback has shape {feedback.shape}, expected {(*shape, 2)}")
            self.feedback = feedback
        if allowed_levels is not None:
            if allowed_levels.shape != shape:
                raise ConfigError(f"{self.name}: frozen kappa has shape {allowed_levels.shape}, expected {shape}")
            self.allowed_levels = allowed_levels.astype(np.int8)
        self.learning = False
        self.current_plan = None

    def end_episode(self) -> None:
        """After an episode: refit the profiles on new data and update kappa (gated, no oracle)."""
        if not self.learning:
            return
        self.refit()
        if self.goals.size == 0:
            return
        start = int(self.goals[0])
        ssp = self._ssp(start, bans=False)
        solved = plan(
            ssp,
            warm_start=None if self.current_plan is None else self.current_plan.values,
            tolerance=self.settings.tolerance,
        )
        self._goal_values[self._goal] = solved.values
        q = all_level_q(ssp, solved.values, only=self.domain.flagged)  # the gates read these only
        self.allowed_levels = update_allowed_levels(
            self.allowed_levels,
            self.domain.flagged,
            self.belief.for_gates(self.settings.explore),
            q,
            self.rng,
            self.settings.kappa,
        )
