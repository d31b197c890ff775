"""The world's side of agent processes over real Zenoh sessions: deadlines, garbage, processes that leave.

A scripted agent (a second peer session in this process) plays the agent processes: it offers robots, gets
ready, and answers each step as the test says (in time, late, with garbage, or not at all).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from multicas.autonomy import CostModel
from multicas.campus import Campus, load_campus
from multicas.domain import build_domain, complete_features
from multicas.feedback import CountsProfile, FeedbackRecord
from multicas.fleet import FleetCompetence
from multicas.runtime import RunConfig
from multicas.runtime.evaluation import Evaluator
from multicas.runtime.fleet_wire import FleetSender
from multicas.runtime.remote import WAIT_ACTION, RemoteRobots
from multicas.runtime.robots import build_local
from multicas.runtime.world_messages import AgentReply, WorldMessage
from multicas.transport import peer_pair
from multicas.transport.config import wait_until
from multicas.types import ACTION_INDEX
from operators.pool import load_pool
from operators.truth import TrueFeedback

pytestmark = pytest.mark.zenoh
RUN = "remote"
NAMES = ["robot_0", "robot_1"]


class ScriptedAgent:
    """Agent processes on one session: ``answer(proc, message)`` returns the payloads to send (or none)."""

    def __init__(self, session: zenoh.Session, procs: dict[str, list[str]]) -> None:
        self.session, self.procs = session, procs
        self.answer: Callable[[str, WorldMessage], list[bytes]] = self.in_time
        self.seen: list[WorldMessage] = []
        #: (the process whose key a message came on, the message)
        self.received: list[tuple[str, WorldMessage]] = []
        self.tokens = {p: session.liveliness().declare_token(f"multicas/{RUN}/agents/{p}/alive") for p in procs}
        self.sub = session.declare_subscriber(f"multicas/{RUN}/world/step/*", self._on)

    def put(self, proc: str, payload: bytes) -> None:
        self.session.put(f"multicas/{RUN}/world/action/{proc}", payload)

    def join(self) -> None:
        for proc, robots in self.procs.items():
            self.put(proc, AgentReply(kind="join", proc=proc, robots=tuple(robots)).to_json())

    def _on(self, sample: zenoh.Sample) -> None:
        message = WorldMessage.from_json(sample.payload.to_bytes())
        proc = str(sample.key_expr).rsplit("/", 1)[-1]  # each process gets its own messages
        self.seen.append(message)
        self.received.append((proc, message))
        if proc in self.procs:
            if message.kind == "welcome":
                self.put(proc, AgentReply(kind="ready", proc=proc, round=message.round).to_json())
            elif message.kind in ("reset", "step"):
                for payload in self.answer(proc, message):
                    self.put(proc, payload)

    def in_time(self, proc: str, message: WorldMessage) -> list[bytes]:
        actions = {a: 6 * 4 + 3 - 4 for a in message.live if a in self.procs[proc]}  # cross alone: 23
        return [AgentReply(kind="act", proc=proc, round=message.round, actions=actions).to_json()]

    def leave(self, proc: str) -> None:
        self.tokens.pop(proc).undeclare()


@pytest.fixture(scope="module")
def small() -> Campus:
    return load_campus("small")


def evaluator(campus: Campus) -> Evaluator:
    """The world's scorer of the robots' starts (the paper's operator's truth)."""
    return Evaluator(campus, load_pool("paper", campus), CostModel())


@pytest.fixture
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    with peer_pair() as sessions:
        yield sessions


def connected(pair, small: Campus, procs: dict[str, list[str]], deadline_s: float = 0.3, fleet=None):
    """A world with ``procs`` joined and ready (the agent offers its robots until the world took them)."""
    world_session, agent_session = pair
    robots = RemoteRobots(world_session, RUN, NAMES, {"robots": 2}, small, evaluator=evaluator(small),
                          step_deadline_s=deadline_s, start_deadline_s=5.0, join_timeout_s=10.0,
                          fleet=fleet)  # fmt: skip
    agent = ScriptedAgent(agent_session, procs)
    stop = threading.Event()

    def offer() -> None:
        while not stop.is_set():
            agent.join()
            stop.wait(0.1)

    joiner = threading.Thread(target=offer)
    joiner.start()
    try:
        robots.connect()
    finally:
        stop.set()
        joiner.join()
    return robots, agent


def start(robots: RemoteRobots) -> dict[str, int]:
    infos = {a: {"pose": (2, 2, -1, ""), "globals": {"time_of_day": "morning"}, "goal": (2, 6)} for a in NAMES}
    robots.begin(0, 0, 1, infos, {a: ("a", "b") for a in NAMES}, False)  # type: ignore[arg-type]
    return robots.act(NAMES)


def test_every_robot_acts_when_its_process_answers_in_time(pair, small: Campus) -> None:
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]})
    try:
        assert start(robots) == {"robot_0": 23, "robot_1": 23}
        assert robots.act(NAMES) == {"robot_0": 23, "robot_1": 23}
        before = time.monotonic()
        report = robots.report()
        assert report["missed_actions"] == 0
        assert report["agents_lost"] == []
        # steps_per_s's window, on the monotonic clock other processes share: from the first reset to the report
        began, ended = report["window_monotonic"]
        assert began < before <= ended <= time.monotonic()
        assert report["agent_processes"] == {"robot_0": ["robot_0"], "robot_1": ["robot_1"]}
    finally:
        robots.close()
    assert wait_until(lambda: agent.seen[-1].kind == "finish", 5.0)


def one_record(robots: RemoteRobots, agent: ScriptedAgent, campus: Campus, robot: str, signal: str) -> FeedbackRecord:
    """One step in which ``robot``'s process sends a record of a door answer with its action; returns it."""
    domain = build_domain(campus, complete_features(campus))
    door = int(np.flatnonzero(domain.obstacle_action == ACTION_INDEX["open"])[0])
    record = FeedbackRecord(
        record_id=FeedbackRecord.new_id(RUN, robot, 0, 1), robot=robot, operator="op_paper", episode=0,
        step=1, action="open", level=1, signal=signal, features=domain.features(door), run=RUN,
    )  # fmt: skip
    in_time = agent.answer
    agent.answer = lambda proc, m: [
        AgentReply(kind="act", proc=proc, round=m.round, actions={proc: 23},
                   records=(record,) if proc == robot else ()).to_json()
    ]  # fmt: skip
    robots.act(NAMES)
    agent.answer = in_time
    assert robots.observe({}, {}, {}) == [record]  # for discovery and the fleet
    return record


def test_each_process_gets_its_own_robots_observations_and_no_records(pair, small: Campus) -> None:
    """A process reads its own robots' observations; records go to discovery and the fleet, never to agents."""
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]})
    try:
        start(robots)
        one_record(robots, agent, small, "robot_0", "approve")
        robots.act(NAMES)
        steps = [(p, m) for p, m in agent.received if m.kind in ("reset", "step")]
        assert {p for p, _ in steps} == {"robot_0", "robot_1"}
        for proc, message in steps:
            assert set(message.robots) <= {proc}, (proc, message.robots)
            assert set(message.live) == {proc}
        raw = [m for _, m in agent.received]
        assert all(m.fleet == () for m in raw)  # no fleet in this world: nothing but observations
    finally:
        robots.close()
    assert wait_until(lambda: {p for p, m in agent.received if m.kind == "finish"} == set(NAMES), 5.0)


def test_the_world_fits_the_fleet_once_and_sends_its_tables_to_every_process(pair, small: Campus) -> None:
    """At the end of an episode every process gets the tables of the feature sets in use, fitted on the
    records the agents sent; the next reset carries the table of a set a feature update brought."""
    complete = build_domain(small, complete_features(small))
    fleet = FleetCompetence(small, CountsProfile)
    sender = FleetSender(fleet, small, complete, NAMES)
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]}, fleet=sender)
    try:
        start(robots)
        one_record(robots, agent, small, "robot_1", "disapprove")
        robots.end_episode()
        assert wait_until(lambda: {p for p, m in agent.received if m.kind == "end"} == set(NAMES), 5.0)
        ends = [m for _, m in agent.received if m.kind == "end"]
        assert all(m.fleet == ends[0].fleet for m in ends)
        assert [(t["action"], t["rows"]) for t in ends[0].fleet] == [("open", 1)]  # no crosswalk answer yet
        assert fleet.fits == 1  # once for both processes
        robots.takers()["robot_0"].set_active_features({**small.active, "door": ("region", "size", "state")}, 1)
        start(robots)
        resets = [m for p, m in agent.received if m.kind == "reset"][-2:]
        assert [tuple(t["features"]) for t in resets[-1].fleet] == [("region", "size", "state")]
    finally:
        robots.close()


def test_the_world_scores_the_plans_it_is_sent_and_a_plan_that_does_not_fit_scores_nan(
    pair, small: Campus, monkeypatch
) -> None:
    """The agent sends its plan, not its scores: the world scores it exactly as a run in process would; a plan
    of the wrong size is a bad reply, its robot's scores are NaN, and the baselines are scored all the same."""
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]})
    config = RunConfig(campus="small", pool="paper", robots=2)
    with monkeypatch.context() as patch:  # an agent process's robots never build the operators' truth
        patch.setattr(TrueFeedback, "__init__", lambda *a: pytest.fail("the agent process read the truth"))
        local = build_local(config, small, load_pool("paper", small), RUN, ["robot_0"], scoring=False)
        info = {"pose": (2, 2, -1, ""), "globals": {"time_of_day": "morning"}, "goal": (2, 6)}
        report = local.start_agents(0, 0, {"robot_0": info}, checkpoint=True)["robot_0"]
    assert local.evaluator is None
    assert report is not None
    short = dataclasses.replace(report.policy, action=report.policy.action[:-1])

    def plans(proc: str, message: WorldMessage) -> list[bytes]:
        start = {proc: report if proc == "robot_0" else dataclasses.replace(report, policy=short)}
        return [AgentReply(kind="act", proc=proc, round=message.round, actions={proc: 23}, starts=start).to_json()]

    agent.answer = plans
    try:
        starts, baselines = robots.begin(0, 0, 0, dict.fromkeys(NAMES, info), dict.fromkeys(NAMES, ("a", "b")), True)
    finally:
        robots.close()
    here = evaluator(small).complete_state(info["pose"], info["globals"])
    expected, rows = evaluator(small).start(0, "robot_0", 0, (2, 6), here, {here}, ("a", "b"), report)
    assert repr(starts["robot_0"]) == repr(expected)  # NaN-safe: the same scores, V(s0), features, task regret
    assert np.isfinite(starts["robot_0"].scores.regret)
    assert np.isfinite(starts["robot_0"].task_regret)
    assert np.isnan(starts["robot_1"].scores.regret)
    assert robots.report()["bad_replies"] == 1
    assert [(r["robot"], r["baseline"]) for r in baselines] == [(a, b) for a in NAMES for b in ("level0", "initial")]
    assert baselines[:2] == rows


def test_a_missing_action_at_the_deadline_makes_the_robot_wait_and_is_counted(pair, small: Campus) -> None:
    robots, agent = connected(pair, small, {"both": NAMES})
    try:
        start(robots)
        agent.answer = lambda proc, m: [
            AgentReply(kind="act", proc=proc, round=m.round, actions={"robot_0": 5}).to_json()
        ]
        assert robots.act(NAMES) == {"robot_0": 5, "robot_1": WAIT_ACTION}
        agent.answer = lambda proc, m: []  # silent: both wait, once the deadline passed
        assert robots.act(NAMES) == {"robot_0": WAIT_ACTION, "robot_1": WAIT_ACTION}
        assert robots.report()["missed_by_robot"] == {"robot_0": 1, "robot_1": 2}
        assert robots.report()["missed_actions"] == 3
    finally:
        robots.close()


def test_garbage_replies_are_counted_and_never_stop_the_world(pair, small: Campus) -> None:
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]})
    try:
        start(robots)

        def garbage_first(proc: str, message: WorldMessage) -> list[bytes]:
            stale = AgentReply(kind="act", proc=proc, round=message.round - 1, actions={proc: 1}).to_json()
            other = AgentReply(kind="act", proc="robot_0", round=message.round, actions={"robot_0": 2}).to_json()
            return [b"\x00\xff", b"{}", b'{"schema":1,"type":"agent_reply","kind":"act"}', stale,
                    *([other] if proc == "robot_1" else []), *agent.in_time(proc, message)]  # fmt: skip

        agent.answer = garbage_first
        assert robots.act(NAMES) == {"robot_0": 23, "robot_1": 23}
        assert robots.report()["bad_replies"] >= 7  # 3 undecodable each, and robot_1 posing as robot_0
        assert robots.report()["missed_actions"] == 0
    finally:
        robots.close()


def test_a_process_that_leaves_is_reported_and_its_robots_wait_while_the_others_go_on(
    pair, small: Campus, caplog
) -> None:
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]}, deadline_s=30.0)
    try:
        start(robots)
        agent.leave("robot_1")
        agent.answer = lambda proc, m: [] if proc == "robot_1" else agent.in_time(proc, m)
        assert robots.act(NAMES) == {"robot_0": 23, "robot_1": WAIT_ACTION}  # well before the 30 s deadline
        assert robots.act(NAMES) == {"robot_0": 23, "robot_1": WAIT_ACTION}
        assert robots.report()["agents_lost"] == ["robot_1"]
    finally:
        robots.close()
    assert "agent process robot_1 (robot_1) left" in caplog.text


def test_a_process_that_leaves_mid_round_does_not_hold_the_round_until_the_deadline(pair, small: Campus) -> None:
    """robot_1's process leaves after the round began, robot_0's reply comes after that: the world goes on as
    soon as it is in (the round waits no more for a process that left), not at the 30 s deadline."""
    robots, agent = connected(pair, small, {"robot_0": ["robot_0"], "robot_1": ["robot_1"]}, deadline_s=30.0)
    try:
        start(robots)

        def leave_late(proc: str, message: WorldMessage) -> list[bytes]:
            if proc == "robot_0":
                late = agent.in_time(proc, message)[0]
                threading.Timer(0.3, agent.put, args=(proc, late)).start()
            else:
                agent.leave(proc)
            return []

        agent.answer = leave_late
        begun = time.monotonic()
        assert robots.act(NAMES) == {"robot_0": 23, "robot_1": WAIT_ACTION}
        assert time.monotonic() - begun < 5.0
        assert robots.report()["agents_lost"] == ["robot_1"]
    finally:
        robots.close()


def test_no_process_for_a_robot_is_a_one_line_error_in_time(pair, small: Campus) -> None:
    from multicas.errors import TransportError

    world_session, _ = pair
    robots = RemoteRobots(
        world_session, RUN, NAMES, {}, small, evaluator=evaluator(small), step_deadline_s=1.0, join_timeout_s=0.5
    )
    try:
        with pytest.raises(TransportError, match=r"no agent process offered robot_0, robot_1 within 0\.5 s"):
            robots.connect()
    finally:
        robots.close()
