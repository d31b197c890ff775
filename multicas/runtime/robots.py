"""The robots' side of a run: CAS agents that start episodes, act, learn and are scored at each start.

The episode loop (:mod:`multicas.runtime.loop`) drives the robots through the :class:`Robots` protocol.
:class:`LocalRobots` holds the agents in this process: ``multicas run`` uses it for every robot, and each
``multicas agent`` process for its own robots (the world then drives them over Zenoh through
:class:`multicas.runtime.remote.RemoteRobots`). Both build the agents with :func:`build_local`, so a robot
gets the same seeds, the same fleet profile seed and the same baselines wherever it runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from multicas.agent import AgentSettings, CASAgent, EpisodeStats
from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.exploration import ExploreSettings
from multicas.feedback import FeedbackRecord
from multicas.fleet import FleetBeliefs, FleetCompetence, RelayedFleet
from multicas.profiles import make_profile_factory
from multicas.runtime.config import RunConfig
from multicas.runtime.evaluation import EpisodeStart, Evaluator, PlanReport, freeze_learner, plan_report
from multicas.runtime.outputs import MetricsRow
from multicas.types import Pose, ResetInfo, StepInfo
from operators.pool import OperatorPool


@dataclass(slots=True)
class EpisodeTotals:
    """A robot's sums over the executions (trials) of one episode."""

    incurred: float = 0.0
    signals: int = 0
    wait_steps: int = 0
    steps: int = 0
    reached_goal: int = 0
    timeouts: int = 0
    outage_steps: int = 0

    def add(self, stats: EpisodeStats) -> None:
        """Add one execution's statistics."""
        self.incurred += stats.incurred_cost
        self.signals += stats.signals
        self.wait_steps += stats.wait_steps
        self.steps += stats.steps
        self.reached_goal += int(stats.reached_goal)


class FeatureTaker(Protocol):
    """What a feature update is applied to (an agent, or the world's stand-in for a remote one)."""

    def set_active_features(self, active: Mapping[str, tuple[str, ...]], version: int | None = None) -> bool:
        """Adopt ``active`` (if newer than the current version)."""
        ...


#: One start per robot (first trial of an episode only) and the baselines' rows on the same tasks.
Starts = tuple[dict[str, EpisodeStart], list[MetricsRow]]


class Robots(Protocol):
    """The robots of a run as the episode loop sees them."""

    def begin(
        self,
        number: int,
        episode: int,
        trial: int,
        infos: Mapping[str, ResetInfo],
        tasks: Mapping[str, tuple[str, str]],
        checkpoint: bool,
    ) -> Starts:
        """Start execution ``number`` (trial ``trial`` of ``episode``); scores and baselines on trial 0."""
        ...

    def act(self, live: Sequence[str]) -> dict[str, int]:
        """The env action of each robot in ``live``."""
        ...

    def observe(
        self, actions: Mapping[str, int], infos: Mapping[str, StepInfo], rewards: Mapping[str, float]
    ) -> list[FeedbackRecord]:
        """Take in a step's outcome; returns the feedback records ready to publish, in the run's order."""
        ...

    def end_trial(self) -> list[FeedbackRecord]:
        """After the last step of an execution: the records still to publish."""
        ...

    def stats(self, name: str) -> EpisodeStats:
        """What robot ``name`` did in the current execution."""
        ...

    def signals_total(self, name: str) -> int:
        """The signals robot ``name`` received so far in the run."""
        ...

    def end_episode(self) -> None:
        """After an episode's last execution: refit and update kappa."""
        ...

    def takers(self) -> Mapping[str, FeatureTaker]:
        """Each robot, as a feature update is applied to it."""
        ...

    def report(self) -> dict[str, object]:
        """What ``config.json`` records about the robots beyond the metrics (empty in process)."""
        ...

    def close(self) -> None:
        """Release the robots (idempotent)."""
        ...


def agent_settings(config: RunConfig) -> AgentSettings:
    """How the robots of ``config`` plan and learn: with shared competence an answer teaches the whole fleet."""
    shared_by = config.robots if _shares_competence(config) else 1
    return AgentSettings(explore=ExploreSettings(mode=config.explore, shared_by=shared_by))


def robot_index(name: str) -> int:
    """The index of robot ``robot_N`` (its seed stream, its operator under a fixed assignment)."""
    return int(name.rsplit("_", 1)[1])


def agent_seeds(config: RunConfig) -> list[np.random.SeedSequence]:
    """One seed sequence per robot, split from the root seed as :func:`multicas.runtime.loop.run` splits it."""
    return list(np.random.SeedSequence(config.seed).spawn(3 + config.robots)[3:])


def _shares_competence(config: RunConfig) -> bool:
    """Whether the run's robots learn lambda as a fleet (``competence="shared"`` and the CAS learner)."""
    return config.competence == "shared" and config.learner == "cas"


def fleet_competence(config: RunConfig, campus: Campus) -> FleetCompetence | None:
    """The run's fleet-wide competence (see :func:`_shares_competence`), or None: its profiles are seeded as
    the first robot's own would be."""
    if not _shares_competence(config):
        return None
    seed = int(agent_seeds(config)[0].generate_state(1)[0] >> 1)
    factory = make_profile_factory(
        config.profile, seed, search=config.ga2m_search, operator_model=config.operator_model
    )
    return FleetCompetence(campus, factory)


def build_local(
    config: RunConfig,
    campus: Campus,
    pool: OperatorPool,
    run_name: str,
    names: Sequence[str],
    *,
    scoring: bool = True,
) -> LocalRobots:
    """The agents ``names`` (of the run's ``robot_0`` ..), seeded as in a run of every robot, with baselines.

    ``scoring=False``: the robots are those of an agent process, scored by the world, so nothing here reads
    the operators' truth, except to hand it to an oracle learner; their fleet-wide profiles are the world's
    (a :class:`~multicas.fleet.RelayedFleet` of the tables it sends).
    """
    settings = agent_settings(config)
    seqs = agent_seeds(config)
    fleet: FleetBeliefs | None = None
    if _shares_competence(config):  # an agent process relays the fleet the world fits
        fleet = fleet_competence(config, campus) if scoring else RelayedFleet()
    agents = {}
    for name in names:
        i = robot_index(name)
        agents[name] = CASAgent(
            name,
            i,
            campus,
            settings=settings,
            run=run_name,
            rng=np.random.default_rng(seqs[i]),
            profile_factory=make_profile_factory(
                config.profile,
                int(seqs[i].generate_state(1)[0] >> 1),
                search=config.ga2m_search,
                operator_model=config.operator_model,
            ),
            fleet=fleet,
        )
    evaluator = Evaluator(campus, pool, settings.costs) if scoring or config.learner == "oracle" else None
    for agent in agents.values():
        if evaluator is not None:
            evaluator.make_baseline(agent, config.learner)
        else:
            freeze_learner(agent, config.learner)
    return LocalRobots(agents, {a: set() for a in names}, evaluator if scoring else None, fleet)


class LocalRobots:
    """Agents in this process (see the module docstring).

    Args:
        agents: the agents by robot name, in the run's order.
        visited: the complete states each robot visited (the visited-states level-optimality).
        evaluator: scores each start against the truth (metrics only); None: the starts are scored elsewhere
            (:meth:`start_agents` only, for an agent process).
        fleet: the fleet-wide competence (fed each record as it is produced), the world's profiles as an agent
            process receives them, or None.
    """

    def __init__(
        self,
        agents: dict[str, CASAgent],
        visited: dict[str, set[int]],
        evaluator: Evaluator | None,
        fleet: FleetBeliefs | None,
    ) -> None:
        self.agents = agents
        self.visited = visited
        self.evaluator = evaluator
        self.fleet = fleet
        self.poses: dict[str, Pose] = {}

    def begin(
        self,
        number: int,
        episode: int,
        trial: int,
        infos: Mapping[str, ResetInfo],
        tasks: Mapping[str, tuple[str, str]],
        checkpoint: bool,
    ) -> Starts:
        """Start every agent named in ``infos`` (see :class:`Robots`)."""
        evaluator = self.evaluator
        if evaluator is None:
            raise ConfigError("these robots are scored elsewhere: start them with start_agents")
        starts: dict[str, EpisodeStart] = {}
        baselines: list[MetricsRow] = []
        for a, report in self.start_agents(number, trial, infos, checkpoint).items():
            here = evaluator.complete_state(infos[a]["pose"], infos[a]["globals"])
            self.visited[a].add(here)
            if report is not None:
                index, goal = self.agents[a].index, infos[a]["goal"]
                starts[a], rows = evaluator.start(episode, a, index, goal, here, self.visited[a], tasks[a], report)
                baselines.extend(rows)
        return starts, baselines

    def start_agents(
        self, number: int, trial: int, infos: Mapping[str, ResetInfo], checkpoint: bool
    ) -> dict[str, PlanReport | None]:
        """Start every agent named in ``infos``; returns what each says of its plan (on trial 0; else None)."""
        reports: dict[str, PlanReport | None] = {}
        for a, info in infos.items():
            agent = self.agents[a]
            self.poses[a] = info["pose"]
            agent.begin_episode(number, info["pose"], info["goal"], info["globals"])
            reports[a] = None if trial != 0 else plan_report(agent, checkpoint)
        return reports

    def act(self, live: Sequence[str]) -> dict[str, int]:
        """The action each agent in ``live`` picks at its pose."""
        return {a: self.agents[a].act(self.poses[a]) for a in live}

    def observe_one(self, name: str, info: StepInfo, reward: float) -> FeedbackRecord | None:
        """One agent takes in its step's outcome; returns its record, if any."""
        record = self.agents[name].observe(info, reward)
        self.poses[name] = info["pose"]
        if self.evaluator is not None:
            self.visited[name].add(self.evaluator.complete_state(info["pose"], info["globals"]))
        if record is not None and isinstance(self.fleet, FleetCompetence):
            self.fleet.add(record)
        return record

    def observe(
        self, actions: Mapping[str, int], infos: Mapping[str, StepInfo], rewards: Mapping[str, float]
    ) -> list[FeedbackRecord]:
        """Every robot that acted takes in its outcome; returns their records in the order they acted."""
        records = []
        for a in actions:
            record = self.observe_one(a, infos[a], float(rewards[a]))
            if record is not None:
                records.append(record)
        return records

    def end_trial(self) -> list[FeedbackRecord]:
        """Nothing is left to publish: every record came out of :meth:`observe`."""
        return []

    def stats(self, name: str) -> EpisodeStats:
        """The agent's own statistics of the current execution."""
        return self.agents[name].stats

    def signals_total(self, name: str) -> int:
        """The agent's signal count."""
        return self.agents[name].signals_total

    def end_episode(self) -> None:
        """Every agent refits and updates kappa."""
        for agent in self.agents.values():
            agent.end_episode()

    def takers(self) -> Mapping[str, FeatureTaker]:
        """The agents themselves."""
        return self.agents

    def report(self) -> dict[str, object]:
        """Nothing beyond the metrics."""
        return {}

    def close(self) -> None:
        """Nothing to release."""
