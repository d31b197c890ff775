"""The world's link to its agent processes over Zenoh: who drives which robots, their liveliness, and rounds.

:class:`AgentLink` lets agent processes join (each offers its robots; the world welcomes them with the
run's settings and waits until each is ready), follows their liveliness tokens (a process that leaves is
reported by name; a round waits no more for it), and runs rounds: a :class:`WorldMessage` to every live
process, each with its own robots' part (on ``world/step/{proc}``), and their replies collected until a
deadline. Replies are decoded as they come, on Zenoh's thread, and the world is woken once a round is
complete (:mod:`multicas.runtime.inbox`). :class:`~multicas.runtime.remote.RemoteRobots` drives the run's
robots over it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh

from multicas.errors import TransportError
from multicas.runtime.inbox import Inbox
from multicas.runtime.world_messages import AgentReply, WorldMessage
from multicas.transport.direct import on_zenoh_thread
from multicas.validation import RecordRules

log = logging.getLogger(__name__)

#: How many bad replies are logged one by one (then every 100th).
_LOGGED = 20


class AgentLink:
    """The agent processes of a run, as the world reaches them (see the module docstring).

    Args:
        session: the world's session (connected to the router the agents use).
        run: the run id in every key.
        names: the run's robots, in order.
        config: the run's settings, sent to the agent processes in the welcome.
        rules: the records of a reply are checked against them.
        start_deadline_s: how long :meth:`connect` waits for the processes to be ready.
        join_timeout_s: how long it waits for agent processes to offer every robot.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        names: Sequence[str],
        config: Mapping[str, Any],
        rules: RecordRules,
        *,
        start_deadline_s: float,
        join_timeout_s: float,
    ) -> None:
        self.run, self.names, self.config, self.rules = run, list(names), dict(config), rules
        self.start_deadline_s, self.join_timeout_s = start_deadline_s, join_timeout_s
        #: process -> its robots; robot -> its process; processes that left (in order).
        self.procs: dict[str, tuple[str, ...]] = {}
        self.owner: dict[str, str] = {}
        self.dead: set[str] = set()
        self.lost: list[str] = []
        self.bad_replies = 0
        #: (event, process, the decoded reply or why it did not decode), from Zenoh's threads.
        self.events: Inbox[tuple[str, str, AgentReply | str | None]] = Inbox()
        self._round = 0
        self._closed = False
        self._prefix = prefix = f"multicas/{run}"
        self._session = session
        #: One publisher per agent process (``world/step/{proc}``), declared when the process joins.
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._sub = session.declare_subscriber(f"{prefix}/world/action/*", on_zenoh_thread(self._on_reply))
        liveliness = session.liveliness()
        self._token = liveliness.declare_token(f"{prefix}/world/alive")
        self._alive = liveliness.declare_subscriber(f"{prefix}/agents/*/alive", self._on_alive, history=True)

    # ------------------------------------------------------------------ events (Zenoh threads)
    def _on_reply(self, sample: zenoh.Sample) -> None:
        """Decode a reply here, on Zenoh's thread, as it comes (:mod:`multicas.runtime.inbox`,
        :mod:`multicas.transport.direct`)."""
        proc = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            reply = AgentReply.from_json(sample.payload.to_bytes(), self.rules)
        except TransportError as err:
            self.events.put(("reply", proc, str(err)))
            return
        answers = (reply.kind, reply.proc) == ("act", proc)
        self.events.put(("reply", proc, reply), (reply.round, proc) if answers else None)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        proc = str(sample.key_expr).split("/")[-2]
        self.events.put(("left" if sample.kind == zenoh.SampleKind.DELETE else "alive", proc, None))

    def _next(self, deadline: float) -> tuple[str, str, AgentReply | None] | None:
        """The next event before ``deadline`` (None when it passed); bad replies counted."""
        got = self.events.get(deadline)
        if got is None:
            return None
        event, proc, reply = got
        if event == "left":
            self._left(proc)
            return event, proc, None
        if event != "reply" or reply is None:
            return event, proc, None
        if isinstance(reply, str):
            self.bad(proc, reply)
            return event, proc, None
        if reply.proc != proc:
            self.bad(proc, f"a reply names process {reply.proc!r}")
            return event, proc, None
        return event, proc, reply

    def bad(self, proc: str, reason: str) -> None:
        """Count (and log, rate-limited) a bad reply of ``proc``: it never stops the world."""
        self.bad_replies += 1
        if self.bad_replies <= _LOGGED or self.bad_replies % 100 == 0:
            log.warning("world: bad reply #%d on world/action/%s: %s", self.bad_replies, proc[:40], reason)

    def _left(self, proc: str) -> None:
        if proc not in self.procs or proc in self.dead:
            return
        self.dead.add(proc)
        self.events.forget(proc)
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
        welcome = self.message("welcome", run=self.run, config=self.config, procs=self.procs)
        payload = welcome.to_json()
        self.send_all(payload)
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
            if reply is not None and reply.kind == "ready" and reply.round == welcome.round:
                ready.add(reply.proc)
            elif (event is None or (reply is not None and reply.kind == "join")) and time.monotonic() - resent > 0.2:
                self.send_all(payload, set(self.procs) - ready)  # one that joined before it subscribed asks again
                resent = time.monotonic()
        log.info("world: %d agent processes ready: %s", len(self.procs), ", ".join(self.procs))

    def _join(self, proc: str, robots: Sequence[str]) -> None:
        if proc in self.procs:
            return
        wrong = [r for r in robots if r not in self.names or r in self.owner]
        if not robots or wrong:
            self.bad(proc, f"join with unknown or taken robots {', '.join(wrong) or '(none)'}")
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
    def send_all(self, payload: bytes, procs: set[str] | None = None) -> None:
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

    def exchange(
        self,
        message: WorldMessage,
        robots: Sequence[str],
        timeout_s: float,
        on_reply: Callable[[AgentReply], None] | None = None,
    ) -> dict[str, AgentReply]:
        """Send ``message`` and collect the replies of the live processes of ``robots`` until the deadline;
        ``on_reply`` is called with each as it comes (else the world is woken once they are all in)."""
        expected = {self.owner[r] for r in robots} - self.dead
        self.events.expect(message.round, () if on_reply else expected)
        self._send(message)
        replies: dict[str, AgentReply] = {}
        deadline = time.monotonic() + timeout_s
        try:
            while expected - set(replies) - self.dead:
                event = self._next(deadline)
                if event is None:
                    break
                reply = event[2]
                if reply is None or (reply.kind, reply.round) != ("act", message.round) or reply.proc in replies:
                    continue
                if reply.proc in expected:
                    replies[reply.proc] = reply
                    if on_reply is not None:
                        on_reply(reply)
        finally:
            self.events.done()
        return replies

    def message(self, kind: str, **fields: Any) -> WorldMessage:
        """A world message of the next round."""
        self._round += 1
        return WorldMessage(kind=kind, round=self._round, **fields)

    def close(self) -> None:
        """Tell the agent processes the run is over and undeclare (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.send_all(self.message("finish").to_json())
            for publisher in self._pubs.values():
                publisher.undeclare()
            for entity in (self._alive, self._token, self._sub):
                entity.undeclare()
        except zenoh.ZError as err:
            log.warning("world: closing its Zenoh entities failed: %s", err)
