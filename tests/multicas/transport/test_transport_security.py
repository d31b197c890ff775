"""Authentication and access control over real Zenoh sessions on loopback: rogues get nothing in or out.

The topology of a distributed run: a router with the run's credentials and access control, the discovery
service, the operators (op_paper's process is down) and one robot, each a client with its own identity.
A rogue is a session without credentials, with a wrong password, or with another role's credentials.
"""

from __future__ import annotations

import contextlib
import os
import stat
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from multicas.discovery.service import DiscoveryService
from multicas.errors import ConfigError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import FeedbackQuery, encode_record
from multicas.store import FeedbackStore
from multicas.transport import keys
from multicas.transport.acks import format_attachment
from multicas.transport.config import TransportConfig, free_port, loopback_endpoint, open_session, wait_until
from multicas.transport.credentials import credentials_main
from multicas.transport.operator_client import ZenohBackend
from multicas.transport.records import RecordPublisher
from multicas.transport.security import Auth, Credentials, access_control, load_credentials
from operators.pool import load_pool
from operators.service import OperatorService

RUN = "sec"
DOOR = {"region": "b1", "size": "small", "color": "red", "mechanism": "push", "state": "closed", "time_of_day": "day"}
#: How long a rogue's declarations get to take effect before we check that they did not.
SETTLE_S = 1.0


def record(i: int, robot: str = "robot_0") -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id(RUN, robot, 0, i),
        robot=robot,
        operator="op_cautious",
        episode=0,
        step=i,
        action="open",
        level=1,
        signal="approve",
        features=DOOR,
        run=RUN,
    )


def query(step: int = 0) -> FeedbackQuery:
    return FeedbackQuery(
        run=RUN, robot="robot_0", robot_index=0, episode=0, step=step, action="open", level=1, features=DOOR
    )


@dataclass
class Campus:
    """A secured run: router, discovery, operators (without op_paper) and robot_0, all clients of the router."""

    endpoint: str
    credentials: Credentials
    store: FeedbackStore
    service: DiscoveryService
    backend: ZenohBackend
    publisher: RecordPublisher

    def client(self, auth: Auth | None) -> TransportConfig:
        return TransportConfig(mode="client", connect=(self.endpoint,), auth=auth)


@pytest.fixture
def campus(tmp_path: Path, credentials: Path, reference_campus: object) -> Iterator[Campus]:
    table = load_credentials(credentials)
    endpoint = loopback_endpoint(free_port())
    router = TransportConfig(mode="router", listen=(endpoint,), auth=table.auth(RUN, "router"))
    pool = load_pool("default", reference_campus)  # type: ignore[arg-type]
    with contextlib.ExitStack() as stack:
        stack.enter_context(open_session(router))

        def session(role: str) -> zenoh.Session:
            config = TransportConfig(mode="client", connect=(endpoint,), auth=table.auth(RUN, role))
            return stack.enter_context(open_session(config))

        store = stack.enter_context(FeedbackStore(tmp_path / "feedback.sqlite"))
        service = stack.enter_context(DiscoveryService(session("discovery"), store, run=RUN, on_step=None))
        stack.enter_context(
            OperatorService(session("operators"), pool, run=RUN, seed=0, operators=["op_cautious", "op_daytime"])
        )
        robot = session("robot_0")
        backend = stack.enter_context(ZenohBackend(robot, RUN, timeout_s=1.0))
        publisher = stack.enter_context(RecordPublisher(robot, RUN, "robot_0"))
        assert backend.wait_alive(["op_cautious", "op_daytime"], 10.0)
        assert publisher.wait_matched(10.0)
        yield Campus(endpoint, table, store, service, backend, publisher)


def rogue_auth(campus: Campus, kind: str) -> Auth | None:
    """The rogue's way in: none, a wrong password, or a real identity of another role."""
    if kind == "none":
        return None
    if kind == "wrong-password":
        real = campus.credentials.auth(RUN, "robot_0")
        return Auth(user=real.user, password="0" * 32, dictionary_file="", access_control="")
    return campus.credentials.auth(RUN, kind)


@contextlib.contextmanager
def rogue_session(campus: Campus, kind: str) -> Iterator[zenoh.Session]:
    """A rogue peer that keeps trying to connect (a client without valid credentials fails to open at all)."""
    auth = rogue_auth(campus, kind)
    if kind in ("none", "wrong-password"):
        with pytest.raises(TransportError, match="cannot open"):
            open_session(campus.client(auth)).__enter__()
    with open_session(TransportConfig(connect=(campus.endpoint,), auth=auth)) as session:
        yield session


def stored_ids(campus: Campus) -> set[str]:
    return {r.record_id for r in campus.store.records()}


@pytest.mark.zenoh
@pytest.mark.parametrize("kind", ["none", "wrong-password", "operators", "discovery", "robot_1"])
def test_a_rogue_cannot_inject_records(campus: Campus, kind: str) -> None:
    with rogue_session(campus, kind) as rogue:
        forged = record(99)
        rogue.put(
            keys.feedback_records(RUN, "robot_0"), encode_record(forged), attachment=format_attachment("a" * 12, 0, -1)
        )
        if kind == "robot_1":  # on its own key, but a record of robot_0: checked on receipt and refused
            rogue.put(
                keys.feedback_records(RUN, "robot_1"),
                encode_record(forged),
                attachment=format_attachment("b" * 12, 0, -1),
            )
        wait_until(lambda: False, SETTLE_S)
        campus.publisher.publish(record(1))
        assert campus.publisher.flush(10.0)
    assert stored_ids(campus) == {record(1).record_id}


@pytest.mark.zenoh
@pytest.mark.parametrize("kind", ["none", "wrong-password", "agents", "robot_0", "discovery", "world"])
def test_a_rogue_cannot_answer_as_an_operator(campus: Campus, kind: str) -> None:
    asked: list[str] = []

    def answer(q: zenoh.Query) -> None:
        with q:
            asked.append(str(q.key_expr))
            q.reply(keys.operator_feedback(RUN, "op_paper"), b"{}")

    with rogue_session(campus, kind) as rogue:
        rogue.declare_queryable(keys.operator_feedback(RUN, "op_paper"), answer, complete=True)
        rogue.liveliness().declare_token(keys.operator_alive(RUN, "op_paper"))
        assert not wait_until(lambda: "op_paper" in campus.backend.alive(), SETTLE_S)
        answers = [campus.backend.ask("op_paper", query(step)) for step in range(5)]
        assert campus.backend.ask("op_cautious", query()).status == "ok"  # the real operators still answer
    assert asked == []
    assert {a.status for a in answers} == {"timeout"}


@pytest.mark.zenoh
@pytest.mark.parametrize("kind", ["none", "wrong-password", "agents", "robot_1", "operators", "world"])
def test_a_rogue_cannot_read_records(campus: Campus, kind: str) -> None:
    seen: list[str] = []
    with rogue_session(campus, kind) as rogue:
        for key in (keys.feedback_records_all(RUN), f"multicas/{RUN}/**"):
            rogue.declare_subscriber(key, lambda s: seen.append(str(s.key_expr)))
        wait_until(lambda: False, SETTLE_S)
        campus.publisher.publish_many(record(i) for i in range(20))
        assert campus.publisher.flush(10.0)
        wait_until(lambda: bool(seen), SETTLE_S)
    assert len(stored_ids(campus)) == 20
    assert [k for k in seen if "/feedback/" in k] == []


@pytest.mark.zenoh
def test_a_squatter_on_the_operators_port_gets_no_query(credentials: Path) -> None:
    """A process listening where the operators should be, without the run's dictionary, is never connected to."""
    endpoint = loopback_endpoint(free_port())
    asked: list[str] = []
    with open_session(TransportConfig(listen=(endpoint,))) as squatter:
        squatter.declare_queryable(keys.operators_feedback_all(RUN), lambda q: asked.append("q"), complete=True)
        squatter.liveliness().declare_token(keys.operator_alive(RUN, "op_paper"))
        auth = load_credentials(credentials).auth(RUN, "agents")
        with pytest.raises(TransportError):
            open_session(TransportConfig(mode="client", connect=(endpoint,), auth=auth)).__enter__()
        with (
            open_session(TransportConfig(connect=(endpoint,), auth=auth)) as robots,
            ZenohBackend(robots, RUN, timeout_s=0.5) as backend,
        ):
            assert not backend.wait_alive(["op_paper"], SETTLE_S)
            assert backend.ask("op_paper", query()).status == "timeout"
    assert asked == []


# --- credentials files and private files ------------------------------------------------------------
def test_credentials_are_written_0600_and_refused_when_others_can_read_them(tmp_path: Path) -> None:
    path = tmp_path / "c"
    assert credentials_main(["--out", str(path), "--robots", "2", "--split"]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    table = load_credentials(path)
    assert sorted(table.users) == sorted(["router", "operators", "discovery", "agents", "world", "robot_0", "robot_1"])
    assert len(set(table.users.values())) == len(table.users)
    one = tmp_path / "c.d" / "robot_1"
    assert stat.S_IMODE(one.stat().st_mode) == 0o600
    assert load_credentials(one).auth(RUN, "agents").user == "robot_1"  # a one-identity file: its only user
    assert credentials_main(["--out", str(path)]) == 2  # never overwritten
    os.chmod(path, 0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        load_credentials(path)


@pytest.mark.parametrize(
    ("text", "reason"),
    [("router\n", ":1: expected USER:PASSWORD"), ("a:b\na:c\n", ":2: user 'a' appears twice"), ("", "no user")],
)
def test_a_bad_credentials_file_is_named_with_its_line(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "creds"
    path.write_text(text)
    path.chmod(0o600)
    with pytest.raises(ConfigError, match=reason) as info:
        load_credentials(path)
    assert str(path) in str(info.value)


def test_the_access_control_denies_by_default_and_lets_each_role_do_only_its_part() -> None:
    acl = access_control(RUN, ["operators", "agents", "robot_0", "world", "stranger"])
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    policies = {p["subjects"][0]: p["rules"] for p in acl["policies"]}

    def allowed(user: str, message: str) -> set[str]:
        return {
            k
            for rule_id in policies[user]
            if "ingress" in rules[rule_id]["flows"] and message in rules[rule_id]["messages"]
            for k in rules[rule_id]["key_exprs"]
        }

    assert allowed("operators", "declare_queryable") >= {f"multicas/{RUN}/operators/*/feedback"}
    assert allowed("operators", "put") == set()
    assert allowed("agents", "put") == {f"multicas/{RUN}/feedback/*", f"multicas/{RUN}/world/action/*"}
    assert allowed("robot_0", "put") == {f"multicas/{RUN}/feedback/robot_0", f"multicas/{RUN}/world/action/robot_0"}
    assert not any(k.startswith(f"multicas/{RUN}/feedback") for k in allowed("agents", "declare_subscriber"))
    # The world publishes the observations and forwards the agents' records; it never acts for a robot.
    assert allowed("world", "put") == {f"multicas/{RUN}/world/step/*", f"multicas/{RUN}/feedback/*"}
    assert not any("world/step" in k for u in ("agents", "robot_0", "operators") for k in allowed(u, "put"))
    assert allowed("stranger", "query") == set()


def test_the_feedback_store_is_created_0600(tmp_path: Path) -> None:
    with FeedbackStore(tmp_path / "feedback.sqlite") as store:
        store.add_many([record(1)])
        for name in ("feedback.sqlite", "feedback.sqlite-wal", "feedback.sqlite-shm"):
            if (tmp_path / name).exists():
                assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o600, name


def test_operators_at_without_credentials_exits_2_with_one_line() -> None:
    argv = ["run", "--operators-at", "tcp/127.0.0.1:7447", "--episodes", "1"]
    proc = subprocess.run([sys.executable, "-m", "multicas.cli", *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "--credentials" in lines[0]


@pytest.mark.zenoh
@pytest.mark.parametrize("kind", ["none", "operators"])
def test_a_listening_discovery_peer_stores_no_forged_record(tmp_path: Path, credentials: Path, kind: str) -> None:
    """As `multicas discovery --listen` (and the in-process sessions of `multicas run`): peers, no router."""
    table = load_credentials(credentials)
    endpoint = loopback_endpoint(free_port())
    rogue = None if kind == "none" else table.auth(RUN, kind)
    with (
        open_session(TransportConfig(listen=(endpoint,), auth=table.auth(RUN, "discovery"))) as listener,
        FeedbackStore(tmp_path / "f.sqlite") as store,
        DiscoveryService(listener, store, run=RUN, on_step=None),
        open_session(TransportConfig(connect=(endpoint,), auth=rogue)) as intruder,
        open_session(TransportConfig(connect=(endpoint,), auth=table.auth(RUN, "robot_0"))) as robot,
        RecordPublisher(robot, RUN, "robot_0") as publisher,
    ):
        intruder.put(keys.feedback_records(RUN, "robot_0"), encode_record(record(99)))
        wait_until(lambda: False, SETTLE_S)
        publisher.publish(record(1))
        assert publisher.flush(10.0)
        assert {r.record_id for r in store.records()} == {record(1).record_id}


def test_insecure_is_loud_in_the_log(caplog: pytest.LogCaptureFixture) -> None:
    import argparse
    import logging

    from multicas.transport.config import auth_from_args

    with caplog.at_level(logging.WARNING):
        assert auth_from_args(argparse.Namespace(insecure=True), run=RUN, role="operators", what="test") is None
    assert any("INSECURE" in r.getMessage() and r.levelno == logging.WARNING for r in caplog.records)
    with pytest.raises(ConfigError, match="--credentials FILE"):
        auth_from_args(argparse.Namespace(insecure=False), run=RUN, role="operators", what="test")
