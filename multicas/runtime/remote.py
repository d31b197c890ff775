"""The world's side of agent processes: the robots of a run driven over Zenoh, with a deadline per step.

:class:`RemoteRobots` is the :class:`~multicas.runtime.robots.Robots` of ``multicas world``. Every step it
sends each agent process a :class:`~multicas.runtime.world_messages.WorldMessage` with its robots'
observations (on ``world/step/{proc}``: a process decodes only its own robots') and waits, until the step
deadline at most, for each live agent process's reply (decoded as it comes, on Zenoh's thread:
:mod:`multicas.runtime.inbox`). A robot whose action is missing at the deadline waits that step (``wait``
alone), logged and counted (``config.json``, ``world.missed_actions``). Agent processes hold liveliness
tokens: one that leaves is reported by name and its robots wait from then on while the others go on.

The world forwards each robot's records to the discovery service and, with a fleet-wide competence, to the
fleet (:class:`~multicas.runtime.fleet_wire.FleetSender`, in the run's order), whose profiles it fits once
and sends to every agent process with the ``end`` and ``reset`` messages. It computes each robot's
execution statistics from the outcomes it applied (a robot whose process is gone still has its metrics, its
plan's scores NaN), and scores every start against the truth from the plan the robot's process sends
(:mod:`multicas.runtime.plan_wire`): the truth stays in the world, one truth cache serves every robot.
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
from multicas.errors import ConfigError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.runtime.evaluation import EpisodeStart, Evaluator
from multicas.runtime.fleet_wire import FleetSender
from multicas.runtime.inbox import Inbox
from multicas.runtime.outputs import MetricsRow
from multicas.runtime.robots import FeatureTaker, Starts, robot_index
from multicas.runtime.world_messages import AgentReply, WorldMessage, reset_observation, step_observation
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
        self.run, self.names, self.config = run, list(names), dict(config)
        self.step_deadline_s, self.start_deadline_s = step_deadline_s, start_deadline_s
        self.join_timeout_s = join_timeout_s
        self.rules, self.evaluator, self.fleet = RecordRules.for_campus(campus), evaluator, fleet
        #: The complete states each robot visited (the visited-states level-optimality).
        self.visited: dict[str, set[int]] = {a: set() for a in self.names}
        self.procs: dict[str, tuple[str, ...]] = {}
        self.owner: dict[str, str] = {}
        self.dead: set[str] = set()
        self.lost: list[str] = []
        self.missed: dict[str, int] = dict.fromkeys(self.names, 0)
        self.bad_replies = 0
        self.updates: dict[str, dict[str, Any]] = {}
        self.rounds_ms: list[float] = []
        #: Wall time between consecutive steps of an execution (a round, the env's step and the bookkeeping).
        self.cycles_ms: list[float] = []
        self._last_act: float | None = None
        self.env_steps = 0
        #: (event, process, the decoded reply or why it did not decode), from Zenoh's threads.
        self._events: Inbox[tuple[str, str, AgentReply | str | None]] = Inbox()
        self._round = 0
        self._pending: dict[str, dict[str, Any]] = {}
        self._ready: list[FeedbackRecord] = []
        self._prefetched: dict[str, int] | None = None
        self._stats = {a: EpisodeStats() for a in self.names}
        self._signals = dict.fromkeys(self.names, 0)
        self._started: float | None = None
        self._closed = False
        self._prefix = prefix = f"multicas/{run}"
        self._session = session
        #: One publisher per agent process (``world/step/{proc}``), declared when the process joins.
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._sub = session.declare_subscriber(f"{prefix}/world/action/*", self._on_reply)
        liveliness = session.liveliness()
        self._token = liveliness.declare_token(f"{prefix}/world/alive")
        self._alive = liveliness.declare_subscriber(f"{prefix}/agents/*/alive", self._on_alive, history=True)

    # ------------------------------------------------------------------ events (Zenoh threads)
    def _on_reply(self, sample: zenoh.Sample) -> None:
        """Decode a reply here, on the subscriber's thread, as it comes (see :mod:`multicas.runtime.inbox`)."""
        proc = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            reply = AgentReply.from_json(sample.payload.to_bytes(), self.rules)
        except TransportError as err:
            self._events.put(("reply", proc, str(err)))
            return
        answers = (reply.kind, reply.proc) == ("act", proc)
        self._events.put(("reply", proc, reply), (reply.round, proc) if answers else None)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        proc = str(sample.key_expr).split("/")[-2]
        self._events.put(("left" if sample.kind == zenoh.SampleKind.DELETE else "alive", proc, None))

    def _next(self, deadline: float) -> tuple[str, str, AgentReply | None] | None:
        """The next event before ``deadline`` (None when it passed); bad replies counted."""
        got = self._events.get(deadline)
        if got is None:
            return None
        event, proc, reply = got
        if event == "left":
            self._left(proc)
            return event, proc, None
        if event != "reply" or reply is None:
            return event, proc, None
        if isinstance(reply, str):
            self._bad(proc, reply)
            return event, proc, None
        if reply.proc != proc:
            self._bad(proc, f"a reply names process {reply.proc!r}")
            return event, proc, None
        return event, proc, reply

    def _bad(self, proc: str, reason: str) -> None:
        self.bad_replies += 1
        if self.bad_replies <= _LOGGED_MISSES or self.bad_replies % 100 == 0:
            log.warning("world: bad reply #%d on world/action/%s: %s", self.bad_replies, proc[:40], reason)

    def _left(self, proc: str) -> None:
        if proc not in self.procs or proc in self.dead:
            return
        self.dead.add(proc)
        self._events.forget(proc)
        self.lost.append(proc)
        robots = ", ".join(self.procs[proc])
        log.error("world: agent process %s (%s) left; its robots wait from now on, the others go on", proc, robots)

    # ------------------------------------------------------------------ start
    def connect(self) -> None:
        """Wait until agent processes offer every robot, send them the run, wait until each is ready.

        Raises:
            TransportError: a robot was offered by no process in time, or a process did not get ready.
        """
        deadline = time.monotonic() + self.join_timeout_s
        while set(self.names) - set(self.owner):
            event = self._next(deadline)
            if event is None:
                missing = sorted(set(self.names) - set(self.owner))
                raise TransportError(
                    f"no agent process offered {', '.join(missing)} within {self.join_timeout_s:g} s "
                    f"(start `multicas agent --run {self.run} --robot ID`)"
                )
            kind, proc, reply = event
            if kind == "left" and proc in self.procs:
                for robot in self.procs.pop(proc):
                    self.owner.pop(robot, None)
                self._pubs.pop(proc).undeclare()
                self.dead.discard(proc)
                self.lost.remove(proc)
            if reply is not None and reply.kind == "join":
                self._join(proc, reply.robots)
        self._round += 1
        welcome = WorldMessage(kind="welcome", round=self._round, run=self.run, config=self.config, procs=self.procs)
        payload = welcome.to_json()
        self._send_all(payload)
        ready: set[str] = set()
        deadline = time.monotonic() + self.start_deadline_s
        resent = time.monotonic()
        while set(self.procs) - ready - self.dead:
            event = self._next(min(deadline, time.monotonic() + 0.5))
            if time.monotonic() >= deadline:
                waiting = sorted(set(self.procs) - ready - self.dead)
                raise TransportError(
                    f"agent processes {', '.join(waiting)} not ready within {self.start_deadline_s:g} s"
                )
            reply = None if event is None else event[2]
            if reply is not None and reply.kind == "ready" and reply.round == self._round:
                ready.add(reply.proc)
            elif (event is None or (reply is not None and reply.kind == "join")) and time.monotonic() - resent > 0.2:
                self._send_all(payload, set(self.procs) - ready)  # one that joined before it subscribed asks again
                resent = time.monotonic()
        log.info("world: %d agent processes ready: %s", len(self.procs), ", ".join(self.procs))

    def _join(self, proc: str, robots: Sequence[str]) -> None:
        if proc in self.procs:
            return
        wrong = [r for r in robots if r not in self.names or r in self.owner]
        if not robots or wrong:
            self._bad(proc, f"join with unknown or taken robots {', '.join(wrong) or '(none)'}")
            return
        self.procs[proc] = tuple(r for r in self.names if r in robots)
        for robot in robots:
            self.owner[robot] = proc
        self._pubs[proc] = self._session.declare_publisher(
            f"{self._prefix}/world/step/{proc}",
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        log.info("world: agent process %s drives %s", proc, ", ".join(robots))

    # ------------------------------------------------------------------ rounds
    def _send_all(self, payload: bytes, procs: set[str] | None = None) -> None:
        """The same message to every live process (or to ``procs``)."""
        for proc, publisher in self._pubs.items():
            if proc not in self.dead and (procs is None or proc in procs):
                publisher.put(payload)

    def _send(self, message: WorldMessage) -> None:
        """``message`` to every live process, each with its own robots' part; a step with nothing for a
        process (none of its robots) is not sent to it."""
        live = {proc: robots for proc, robots in self.procs.items() if proc not in self.dead}
        for proc, payload in message.encode_for(live, skip_empty=message.kind == "step").items():
            self._pubs[proc].put(payload)

    def _exchange(self, message: WorldMessage, robots: Sequence[str], timeout_s: float) -> dict[str, AgentReply]:
        """Send ``message`` and collect the replies of the live processes of ``robots`` until the deadline."""
        expected = {self.owner[r] for r in robots} - self.dead
        begun = time.perf_counter()
        self._events.expect(message.round, expected)
        self._send(message)
        replies: dict[str, AgentReply] = {}
        deadline = time.monotonic() + timeout_s
        try:
            while expected - set(replies) - self.dead:
                event = self._next(deadline)
                if event is None:
                    break
                reply = event[2]
                if reply is not None and (reply.kind, reply.round) == ("act", message.round) and reply.proc in expected:
                    replies[reply.proc] = reply
        finally:
            self._events.done()
        if message.kind == "step" and message.live and replies and not expected - set(replies):
            self.rounds_ms.append((time.perf_counter() - begun) * 1000.0)
        return replies

    def _actions(self, replies: Mapping[str, AgentReply], live: Sequence[str], step: int) -> dict[str, int]:
        """Each live robot's action from its process's reply, or a wait (counted) where it is missing."""
        actions = {}
        for robot in live:
            reply = replies.get(self.owner[robot])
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
                if record.robot in self.procs[proc]:
                    own_records.setdefault(record.robot, []).append(record)
                else:
                    self._bad(proc, f"a record of {record.robot!r}, not one of its robots")
        for robot in self.names:
            self._ready.extend(own_records.get(robot, ()))
        return actions

    def _message(self, kind: str, **fields: Any) -> WorldMessage:
        self._round += 1
        return WorldMessage(kind=kind, round=self._round, **fields)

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
            self._started = time.perf_counter()
        self._stats = {a: EpisodeStats() for a in self.names}
        robots = {a: reset_observation(i["pose"], i["globals"], tasks[a], i["goal"]) for a, i in infos.items()}
        updates, self.updates = self.updates, {}
        fields = {"episode": episode, "trial": trial, "number": number, "checkpoint": checkpoint}
        fleet = () if self.fleet is None else self.fleet.at_start()
        message = self._message("reset", robots=robots, live=tuple(infos), updates=updates, fleet=fleet, **fields)
        replies = self._exchange(message, list(infos), self.start_deadline_s)
        self._prefetched = self._actions(replies, list(infos), 0)
        here = {a: self.evaluator.complete_state(i["pose"], i["globals"]) for a, i in infos.items()}
        for a, state in here.items():
            self.visited[a].add(state)
        if trial != 0:
            return {}, []
        starts: dict[str, EpisodeStart] = {}
        baselines: list[MetricsRow] = []
        for a, info in infos.items():
            reply = replies.get(self.owner[a])
            got = None if reply is None else reply.starts.get(a)  # None: its process is gone or late
            task = (episode, a, robot_index(a), info["goal"], here[a], self.visited[a], tasks[a])
            try:
                starts[a], rows = self.evaluator.start(*task, got)
            except ConfigError as err:  # a plan that does not fit the campus: the row is written, with NaN scores
                self._bad(self.owner[a], f"the plan of {a}: {err}")
                starts[a], rows = self.evaluator.start(*task, None)
            baselines.extend(rows)
        return starts, baselines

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
        message = self._message("step", robots=pending, live=tuple(live))
        replies = self._exchange(message, sorted(set(pending) | set(live)), self.step_deadline_s)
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
            message = self._message("step", robots=pending, live=())
            replies = self._exchange(message, sorted(pending), self.step_deadline_s)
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
        self._send_all(self._message("end", fleet=() if self.fleet is None else self.fleet.at_end()).to_json())

    def takers(self) -> Mapping[str, FeatureTaker]:
        """Stand-ins that send feature updates with the next reset."""
        return {a: _Taker(self, a) for a in self.names}

    def report(self) -> dict[str, object]:
        """Missed actions, lost processes, bad replies, the step rounds (observations published -> every live
        robot's action in) and the step cycles (``config.json``'s ``world``)."""
        rounds = np.asarray(self.rounds_ms) if self.rounds_ms else np.asarray([float("nan")])
        cycles = np.asarray(self.cycles_ms) if self.cycles_ms else np.asarray([float("nan")])
        return {
            "agent_processes": {p: list(r) for p, r in self.procs.items()},
            "missed_actions": sum(self.missed.values()),
            "missed_by_robot": dict(self.missed),
            "agents_lost": list(self.lost),
            "bad_replies": self.bad_replies,
            "step_deadline_s": self.step_deadline_s,
            "env_steps": self.env_steps,
            "round_ms_p50": round(float(np.percentile(rounds, 50)), 3),
            "round_ms_p99": round(float(np.percentile(rounds, 99)), 3),
            "stepping_steps_per_s": round(1000.0 / float(np.mean(cycles)), 2),
            "step_cycle_ms_p50": round(float(np.percentile(cycles, 50)), 3),
            "steps_per_s": round(self.env_steps / max(time.perf_counter() - (self._started or 0.0), 1e-9), 2),
        }

    def close(self) -> None:
        """Tell the agent processes the run is over and undeclare (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_all(self._message("finish").to_json())
            for publisher in self._pubs.values():
                publisher.undeclare()
            for entity in (self._alive, self._token, self._sub):
                entity.undeclare()
        except zenoh.ZError as err:
            log.warning("world: closing its Zenoh entities failed: %s", err)
