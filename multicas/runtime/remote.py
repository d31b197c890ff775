"""The world's side of agent processes: the robots of a run driven over Zenoh, with a deadline per step.

:class:`RemoteRobots` is the :class:`~multicas.runtime.robots.Robots` of ``multicas world``. Every step it
sends each agent process a :class:`~multicas.runtime.world_messages.WorldMessage` with its robots'
observations (on ``world/step/{proc}``: a process decodes only its own robots') and waits, until the step
deadline at most, for each live agent process's reply (the joining, the rounds and the liveliness are
:class:`~multicas.runtime.agent_link.AgentLink`'s). A robot whose action is missing at the deadline waits
that step (``wait`` alone), logged and counted (``config.json``, ``world.missed_actions``); the robots of a
process that left wait from then on while the others go on.

The world forwards each robot's records to the discovery service and, with a fleet-wide competence, to the
fleet (:class:`~multicas.runtime.fleet_wire.FleetSender`, in the run's order), whose profiles it fits once
and sends to every agent process with the ``end`` and ``reset`` messages. It computes each robot's
execution statistics from the outcomes it applied (a robot whose process is gone still has its metrics, its
plan's scores NaN), and scores every start against the truth from the plan the robot's process sends
(:mod:`multicas.runtime.plan_wire`), each process's as its reply to the reset comes, while the others still
plan: the truth stays in the world, one truth cache serves every robot.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import zenoh

from multicas.agent import EpisodeStats
from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.feedback import FeedbackRecord
from multicas.runtime.agent_link import AgentLink
from multicas.runtime.evaluation import EpisodeStart, Evaluator, PlanReport
from multicas.runtime.fleet_wire import FleetSender
from multicas.runtime.observations import reset_observation, step_observation
from multicas.runtime.outputs import MetricsRow
from multicas.runtime.robots import FeatureTaker, Starts, robot_index
from multicas.runtime.world_messages import AgentReply
from multicas.types import N_LEVELS, WAIT, AnswerStatus, ResetInfo, StepInfo
from multicas.validation import RecordRules

log = logging.getLogger(__name__)

#: What a robot does when its action is missing at the deadline: wait, alone (nobody is asked).
WAIT_ACTION = WAIT * N_LEVELS + 3
#: How many missed actions are logged one by one (then every 100th).
_LOGGED_MISSES = 20


class _Taker:
    """A remote robot as a feature update sees it: the update goes out with the next reset."""

    def __init__(self, owner: RemoteRobots, name: str) -> None:
        self.owner, self.name = owner, name

    def set_active_features(self, active: Mapping[str, tuple[str, ...]], version: int | None = None) -> bool:
        self.owner.updates[self.name] = {"active": {k: list(v) for k, v in active.items()}, "version": version}
        if self.owner.fleet is not None:
            self.owner.fleet.follow(self.name, active, version)
        return True


class RemoteRobots:
    """The robots of agent processes (see the module docstring).

    Args:
        session: the world's session (connected to the router the agents use).
        run: the run id in every key.
        names: the run's robots, in order.
        config: the run's settings, sent to the agent processes (``dataclasses.asdict`` of a RunConfig).
        campus: records are checked against it.
        evaluator: scores each robot's start (the plan its process sends) against the truth, for the metrics.
        step_deadline_s: how long the world waits for a step's actions.
        start_deadline_s: how long it waits for the replies to a reset (planning and scoring take longer).
        join_timeout_s: how long it waits for agent processes to offer every robot.
        fleet: the fleet-wide competence whose profiles the agent processes plan with, or None.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        names: Sequence[str],
        config: Mapping[str, Any],
        campus: Campus,
        *,
        evaluator: Evaluator,
        step_deadline_s: float,
        start_deadline_s: float = 300.0,
        join_timeout_s: float = 60.0,
        fleet: FleetSender | None = None,
    ) -> None:
        self.run, self.names, self.step_deadline_s = run, list(names), step_deadline_s
        self.evaluator, self.fleet = evaluator, fleet
        self.link = AgentLink(
            session,
            run,
            names,
            config,
            RecordRules.for_campus(campus),
            start_deadline_s=start_deadline_s,
            join_timeout_s=join_timeout_s,
        )
        #: The complete states each robot visited (the visited-states level-optimality).
        self.visited: dict[str, set[int]] = {a: set() for a in self.names}
        self.missed: dict[str, int] = dict.fromkeys(self.names, 0)
        self.updates: dict[str, dict[str, Any]] = {}
        #: Step rounds: the world publishes a step's observations -> every live robot's action is in.
        self.rounds_ms: list[float] = []
        #: Wall time between consecutive steps of an execution (a round, the env's step and the bookkeeping).
        self.cycles_ms: list[float] = []
        self._last_act: float | None = None
        self.env_steps = 0
        self._pending: dict[str, dict[str, Any]] = {}
        self._ready: list[FeedbackRecord] = []
        self._prefetched: dict[str, int] | None = None
        self._stats = {a: EpisodeStats() for a in self.names}
        self._signals = dict.fromkeys(self.names, 0)
        self._started: float | None = None  # the first reset, on the monotonic clock every process shares

    def connect(self) -> None:
        """Wait until agent processes offer every robot, send them the run, wait until each is ready.

        Raises:
            TransportError: a robot was offered by no process in time, or a process did not get ready.
        """
        self.link.connect()

    def _actions(self, replies: Mapping[str, AgentReply], live: Sequence[str], step: int) -> dict[str, int]:
        """Each live robot's action from its process's reply, or a wait (counted) where it is missing."""
        actions = {}
        for robot in live:
            reply = replies.get(self.link.owner[robot])
            action = None if reply is None else reply.actions.get(robot)
            if action is None:
                action = WAIT_ACTION
                self.missed[robot] += 1
                total = sum(self.missed.values())
                if total <= _LOGGED_MISSES or total % 100 == 0:
                    log.warning(
                        "world: no action from %s by the deadline at step %d: it waits (miss #%d)", robot, step, total
                    )
            actions[robot] = action
        own_records: dict[str, list[FeedbackRecord]] = {}
        for proc, reply in replies.items():
            for record in reply.records:
                if record.robot in self.link.procs[proc]:
                    own_records.setdefault(record.robot, []).append(record)
                else:
                    self.link.bad(proc, f"a record of {record.robot!r}, not one of its robots")
        for robot in self.names:
            self._ready.extend(own_records.get(robot, ()))
        return actions

    # ------------------------------------------------------------------ the Robots protocol
    def begin(
        self,
        number: int,
        episode: int,
        trial: int,
        infos: Mapping[str, ResetInfo],
        tasks: Mapping[str, tuple[str, str]],
        checkpoint: bool,
    ) -> Starts:
        """Send the reset, wait for the starts and the first actions (start deadline)."""
        if self._started is None:
            self._started = time.monotonic()
        self._stats = {a: EpisodeStats() for a in self.names}
        robots = {a: reset_observation(i["pose"], i["globals"], tasks[a], i["goal"]) for a, i in infos.items()}
        updates, self.updates = self.updates, {}
        fields = {"episode": episode, "trial": trial, "number": number, "checkpoint": checkpoint}
        fleet = () if self.fleet is None else self.fleet.at_start()
        message = self.link.message("reset", robots=robots, live=tuple(infos), updates=updates, fleet=fleet, **fields)
        here = {a: self.evaluator.complete_state(i["pose"], i["globals"]) for a, i in infos.items()}
        for a, state in here.items():
            self.visited[a].add(state)
        scored: dict[str, tuple[EpisodeStart, list[MetricsRow]]] = {}

        def score(robot: str, got: PlanReport | None) -> None:
            task = (episode, robot, robot_index(robot), infos[robot]["goal"], here[robot], self.visited[robot])
            try:
                scored[robot] = self.evaluator.start(*task, tasks[robot], got)
            except ConfigError as err:  # a plan that does not fit the campus: the row is written, with NaN scores
                self.link.bad(self.link.owner[robot], f"the plan of {robot}: {err}")
                scored[robot] = self.evaluator.start(*task, tasks[robot], None)

        def on_reply(reply: AgentReply) -> None:  # scored as each process answers, while the others still plan
            for robot in self.link.procs[reply.proc]:
                if robot in infos:
                    score(robot, reply.starts.get(robot))

        replies = self.link.exchange(message, list(infos), self.link.start_deadline_s, None if trial else on_reply)
        self._prefetched = self._actions(replies, list(infos), 0)
        if trial != 0:
            return {}, []
        for robot in infos.keys() - scored.keys():
            score(robot, None)  # its process is gone or late
        return {a: scored[a][0] for a in infos}, [row for a in infos for row in scored[a][1]]

    def act(self, live: Sequence[str]) -> dict[str, int]:
        """The actions of the first step (fetched with the reset), or one round with the agent processes."""
        self.env_steps += 1
        now = time.perf_counter()
        if self._prefetched is not None:
            actions, self._prefetched = self._prefetched, None
            self._last_act = now
            return {a: actions[a] for a in live}
        if self._last_act is not None:
            self.cycles_ms.append((now - self._last_act) * 1000.0)
        self._last_act = now
        pending, self._pending = self._pending, {}
        message = self.link.message("step", robots=pending, live=tuple(live))
        robots = sorted(set(pending) | set(live))
        expected = {self.link.owner[r] for r in robots} - self.link.dead
        begun = time.perf_counter()
        replies = self.link.exchange(message, robots, self.step_deadline_s)
        if live and replies and not expected - set(replies):
            self.rounds_ms.append((time.perf_counter() - begun) * 1000.0)
        return self._actions(replies, live, self.env_steps)

    def observe(
        self, actions: Mapping[str, int], infos: Mapping[str, StepInfo], rewards: Mapping[str, float]
    ) -> list[FeedbackRecord]:
        """Count the outcomes (the robots' statistics), keep them for the next message; returns the records
        the agents sent with this step's actions."""
        for a, action in actions.items():
            info, reward = infos[a], float(rewards[a])
            stats = self._stats[a]
            stats.incurred_cost -= reward
            stats.steps += 1
            stats.wait_steps += bool(info["waited"])
            stats.reached_goal = stats.reached_goal or bool(info["at_goal"])
            level = action % N_LEVELS
            if info["status"] is AnswerStatus.OK and level in (1, 2) and info["signal"] is not None:
                stats.signals += 1
                self._signals[a] += 1
            self._pending[a] = step_observation(info, reward, action)
            self.visited[a].add(self.evaluator.complete_state(info["pose"], info["globals"]))
        return self._take_ready()

    def _take_ready(self) -> list[FeedbackRecord]:
        ready, self._ready = self._ready, []
        if self.fleet is not None:
            self.fleet.add(ready)
        return ready

    def end_trial(self) -> list[FeedbackRecord]:
        """Send the last step's outcome and collect the records it produced."""
        pending, self._pending = self._pending, {}
        self._last_act = None
        if pending:
            message = self.link.message("step", robots=pending, live=())
            replies = self.link.exchange(message, sorted(pending), self.step_deadline_s)
            self._actions(replies, (), self.env_steps)
        return self._take_ready()

    def stats(self, name: str) -> EpisodeStats:
        """Robot ``name``'s statistics of the current execution, from the outcomes the world applied."""
        return self._stats[name]

    def signals_total(self, name: str) -> int:
        """Robot ``name``'s signals so far."""
        return self._signals[name]

    def end_episode(self) -> None:
        """Tell the agent processes the episode is over (they refit and update kappa before the next reset)."""
        self.link.send_all(self.link.message("end", fleet=() if self.fleet is None else self.fleet.at_end()).to_json())

    def takers(self) -> Mapping[str, FeatureTaker]:
        """Stand-ins that send feature updates with the next reset."""
        return {a: _Taker(self, a) for a in self.names}

    def report(self) -> dict[str, object]:
        """Missed actions, lost processes, bad replies, the step rounds (observations published -> every live
        robot's action in) and the step cycles (``config.json``'s ``world``)."""
        rounds = np.asarray(self.rounds_ms) if self.rounds_ms else np.asarray([float("nan")])
        cycles = np.asarray(self.cycles_ms) if self.cycles_ms else np.asarray([float("nan")])
        now = time.monotonic()
        return {
            "agent_processes": {p: list(r) for p, r in self.link.procs.items()},
            "missed_actions": sum(self.missed.values()),
            "missed_by_robot": dict(self.missed),
            "agents_lost": list(self.link.lost),
            "bad_replies": self.link.bad_replies,
            "step_deadline_s": self.step_deadline_s,
            "env_steps": self.env_steps,
            "round_ms_p50": round(float(np.percentile(rounds, 50)), 3),
            "round_ms_p99": round(float(np.percentile(rounds, 99)), 3),
            "stepping_steps_per_s": round(1000.0 / float(np.mean(cycles)), 2),
            "step_cycle_ms_p50": round(float(np.percentile(cycles, 50)), 3),
            "steps_per_s": round(self.env_steps / max(now - (self._started or 0.0), 1e-9), 2),
            # The window of steps_per_s (a benchmark reads the other processes' CPU in it).
            "window_monotonic": None if self._started is None else [self._started, now],
        }

    def close(self) -> None:
        """Tell the agent processes the run is over and undeclare (idempotent)."""
        self.link.close()
