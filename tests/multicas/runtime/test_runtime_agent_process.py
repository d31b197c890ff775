"""An agent process's side of the world protocol over real sessions: garbage never kills it, bad settings
and a world that leaves end it with one line, and it always offers its robots until welcomed."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator

import pytest
import zenoh
from service_helpers import DOOR

from multicas.campus import load_campus
from multicas.domain import build_domain, complete_features
from multicas.errors import ConfigError, TransportError
from multicas.feedback import CountsProfile, FeedbackRecord
from multicas.fleet import FleetCompetence, RelayedFleet
from multicas.runtime import RunConfig
from multicas.runtime.agent_process import AgentProcess, parse_robots
from multicas.runtime.fleet_wire import FleetSender
from multicas.runtime.world_messages import AgentReply, WorldMessage
from multicas.transport import peer_pair
from multicas.transport.config import wait_until

pytestmark = pytest.mark.zenoh
RUN = "agentproc"
STEP = f"multicas/{RUN}/world/step/robot_0"


@pytest.fixture
def agent() -> Iterator[tuple[zenoh.Session, AgentProcess, list[AgentReply], dict[str, BaseException | None]]]:
    with peer_pair() as (world, session):
        replies: list[AgentReply] = []
        world.declare_subscriber(
            f"multicas/{RUN}/world/action/*", lambda s: replies.append(AgentReply.from_json(s.payload.to_bytes()))
        )
        process = AgentProcess(session, RUN, ["robot_0"], idle_timeout_s=60.0)
        stop = threading.Event()
        outcome: dict[str, BaseException | None] = {"error": None}

        def serve() -> None:
            try:
                process.serve(stop)
            except (ConfigError, TransportError) as err:
                outcome["error"] = err

        thread = threading.Thread(target=serve)
        thread.start()
        try:
            yield world, process, replies, outcome
        finally:
            stop.set()
            thread.join(10.0)
            process.close()


def to_agent(world: zenoh.Session, payload: bytes) -> None:
    """Put to the agent as the world's publishers do: blocking when the agent's side is busy, never dropped
    (a plain put drops under congestion: a 100 KB message behind four others on the agent's callback thread
    went missing once in CI)."""
    world.put(STEP, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def welcome(config: dict[str, object]) -> bytes:
    return WorldMessage(kind="welcome", round=1, run=RUN, config=config, procs={"robot_0": ("robot_0",)}).to_json()


def test_it_offers_its_robots_and_counts_garbage_without_dying(agent) -> None:
    world, process, replies, outcome = agent
    assert wait_until(lambda: any(r.kind == "join" and r.robots == ("robot_0",) for r in replies), 10.0)
    for payload in (b"\xff", b"{}", b"[]", b'{"schema":1,"type":"world_step","kind":"step"}', b"x" * 100_000):
        to_agent(world, payload)
    assert wait_until(lambda: process.bad_messages == 5, 10.0)
    assert outcome["error"] is None
    assert wait_until(lambda: sum(r.kind == "join" for r in replies) >= 3, 10.0)  # still offering


def test_bad_run_settings_end_it_with_one_line(agent) -> None:
    world, _, replies, outcome = agent
    assert wait_until(lambda: bool(replies), 10.0)
    for _ in range(20):
        to_agent(world, welcome({"campus": "no-such-campus", "robots": 1}))
        if wait_until(lambda: outcome["error"] is not None, 0.5):
            break
    assert isinstance(outcome["error"], ConfigError)
    assert "the run's settings from the world" in str(outcome["error"])
    assert "\n" not in str(outcome["error"])


def test_a_world_that_leaves_before_the_finish_ends_it(agent) -> None:
    world, _, replies, outcome = agent
    token = world.liveliness().declare_token(f"multicas/{RUN}/world/alive")
    config = dataclasses.asdict(RunConfig(campus="small", robots=1, profile="counts"))
    for _ in range(120):  # the world welcomes again while the process is not ready (as RemoteRobots does)
        to_agent(world, welcome(config))
        if wait_until(lambda: any(r.kind == "ready" for r in replies), 0.5):
            break
    assert any(r.kind == "ready" for r in replies)
    token.undeclare()
    assert wait_until(lambda: outcome["error"] is not None, 10.0)
    assert "left before the run finished" in str(outcome["error"])


@pytest.mark.parametrize(
    ("robot", "robots", "expected"),
    [("robot_3", None, ["robot_3"]), (None, "robot_0, robot_12", ["robot_0", "robot_12"])],
)
def test_robots_are_parsed(robot, robots, expected) -> None:
    assert parse_robots(robot, robots) == expected


@pytest.mark.parametrize(
    ("robot", "robots"), [(None, None), ("robot_0", "robot_1"), ("robot_01", None), (None, "robot_1,,robot_2")]
)
def test_bad_robots_are_refused(robot, robots) -> None:
    with pytest.raises(ConfigError):
        parse_robots(robot, robots)


def test_a_bad_fleet_table_is_a_bad_message_and_a_good_one_is_taken(agent) -> None:
    """The fleet's tables are checked against the campus: a broken one is counted and skipped, never fatal."""
    world, process, replies, outcome = agent
    config = dataclasses.asdict(RunConfig(campus="small", robots=1, profile="counts"))
    for _ in range(120):
        to_agent(world, welcome(config))
        if wait_until(lambda: any(r.kind == "ready" for r in replies), 0.5):
            break
    assert process.local is not None
    fleet = process.local.fleet
    assert isinstance(fleet, RelayedFleet)  # shared competence (the default): the world's tables
    campus = load_campus("small")
    complete = build_domain(campus, complete_features(campus))
    sender = FleetSender(FleetCompetence(campus, CountsProfile), campus, complete, ["robot_0"])
    sender.add([FeedbackRecord(
        record_id=FeedbackRecord.new_id(RUN, "robot_0", 0, 1), robot="robot_0", operator="op_paper", episode=0,
        step=1, action="open", level=1, signal="approve", features=DOOR, run=RUN,
    )])  # fmt: skip
    good = sender.at_end()
    bad = ({**good[0], "cardinality": [1, 1]},)
    to_agent(world, WorldMessage(kind="end", round=2, fleet=bad).to_json())
    assert wait_until(lambda: process.bad_messages == 1, 10.0)
    assert fleet.fitted("open", ("region", "state")) is None
    to_agent(world, WorldMessage(kind="end", round=3, fleet=good).to_json())
    assert wait_until(lambda: fleet.fitted("open", ("region", "state")) is not None, 10.0)
    assert process.bad_messages == 1
    assert outcome["error"] is None
