"""Access control of the world protocol over a real router: only the world publishes observations, only a
robot's own identity (or ``agents``) acts for it and reads its observations, only the world holds the world's
liveliness token."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from multicas.transport.config import TransportConfig, free_port, loopback_endpoint, open_session, wait_until
from multicas.transport.security import Credentials, load_credentials

pytestmark = pytest.mark.zenoh
RUN = "wacl"
STEP = f"multicas/{RUN}/world/step/robot_1"
SETTLE_S = 1.0


@pytest.fixture
def router(credentials: Path) -> Iterator[tuple[str, Credentials]]:
    table = load_credentials(credentials)
    endpoint = loopback_endpoint(free_port())
    config = TransportConfig(mode="router", listen=(endpoint,), auth=table.auth(RUN, "router"))
    with open_session(config):
        yield endpoint, table


@contextlib.contextmanager
def client(router: tuple[str, Credentials], role: str) -> Iterator[zenoh.Session]:
    endpoint, table = router
    with open_session(TransportConfig(mode="client", connect=(endpoint,), auth=table.auth(RUN, role))) as session:
        yield session


@pytest.mark.parametrize("rogue", ["agents", "robot_0", "operators", "discovery", "router"])
def test_only_the_world_publishes_observations(router, rogue: str) -> None:
    seen: list[bytes] = []
    with client(router, "robot_1") as agent, client(router, rogue) as other, client(router, "world") as world:
        agent.declare_subscriber(STEP, lambda s: seen.append(s.payload.to_bytes()))
        wait_until(lambda: False, SETTLE_S)
        for _ in range(5):
            other.put(STEP, b"forged observation")
        wait_until(lambda: False, SETTLE_S)
        assert seen == []
        world.put(STEP, b"observation")  # the world's own goes through
        assert wait_until(lambda: seen == [b"observation"], 5.0)


@pytest.mark.parametrize(("reader", "delivered"), [
    ("robot_1", True), ("agents", True), ("robot_0", False), ("operators", False), ("discovery", False),
])  # fmt: skip
def test_a_robot_reads_only_its_own_observations(router, reader: str, delivered: bool) -> None:
    seen: list[bytes] = []
    with client(router, reader) as agent, client(router, "world") as world:
        agent.declare_subscriber(STEP, lambda s: seen.append(s.payload.to_bytes()))
        wait_until(lambda: False, SETTLE_S)
        world.put(STEP, b"observation of robot_1")
        if delivered:
            assert wait_until(lambda: seen == [b"observation of robot_1"], 5.0)
        else:
            wait_until(lambda: False, SETTLE_S)
            assert seen == []


@pytest.mark.parametrize(("actor", "key", "delivered"), [
    ("robot_1", "robot_1", True), ("agents", "robot_0", True), ("robot_1", "robot_0", False),
    ("world", "robot_0", False), ("operators", "robot_0", False),
])  # fmt: skip
def test_a_robot_acts_only_on_its_own_key(router, actor: str, key: str, delivered: bool) -> None:
    seen: list[str] = []
    with client(router, "world") as world, client(router, actor) as rogue:
        world.declare_subscriber(f"multicas/{RUN}/world/action/*", lambda s: seen.append(str(s.key_expr)))
        wait_until(lambda: False, SETTLE_S)
        rogue.put(f"multicas/{RUN}/world/action/{key}", b"{}")
        assert wait_until(lambda: bool(seen), 3.0 if delivered else SETTLE_S) is delivered


@pytest.mark.parametrize("rogue", ["agents", "robot_0", "operators", "discovery"])
def test_nobody_but_the_world_declares_its_token(router, rogue: str) -> None:
    events: list[str] = []
    with client(router, "robot_1") as agent, client(router, rogue) as other:
        agent.liveliness().declare_subscriber(
            f"multicas/{RUN}/world/alive", lambda s: events.append(str(s.kind)), history=True
        )
        other.liveliness().declare_token(f"multicas/{RUN}/world/alive")
        assert not wait_until(lambda: bool(events), SETTLE_S)
        with client(router, "world") as world:
            world.liveliness().declare_token(f"multicas/{RUN}/world/alive")
            assert wait_until(lambda: bool(events), 5.0)
