"""Tests of multicas.transport: key expressions, the loopback-only configuration, sessions and the router."""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from multicas.errors import ConfigError, TransportError
from multicas.messages import FeedbackQuery
from multicas.transport import (
    TransportConfig,
    ZenohBackend,
    free_port,
    keys,
    loopback_endpoint,
    open_session,
    peer_cluster,
    wait_until,
    zenoh_config,
)
from multicas.transport.config import parse_endpoint
from multicas.transport.process import ServiceProcess
from multicas.transport.router import router_main
from multicas.transport.security import load_credentials


# --- keys -----------------------------------------------------------------------------------------
def test_keys_follow_the_architecture() -> None:
    assert keys.operator_feedback("r1", "op_a") == "multicas/r1/operators/op_a/feedback"
    assert keys.operator_alive("r1", "op_a") == "multicas/r1/operators/op_a/alive"
    assert keys.operators_alive_all("r1") == "multicas/r1/operators/*/alive"
    assert keys.operators_feedback_all("r1") == "multicas/r1/operators/*/feedback"
    assert keys.feedback_records("r1", "robot_0") == "multicas/r1/feedback/robot_0"
    assert keys.feedback_records_all("r1") == "multicas/r1/feedback/*"
    assert keys.discovery_features("r1") == "multicas/r1/discovery/features"
    assert keys.discovery_step("r1") == "multicas/r1/discovery/step"
    for key in (keys.operator_feedback("r-1.x", "op_a"), keys.operators_alive_all("r"), keys.feedback_records_all("r")):
        assert str(zenoh.KeyExpr(key)) == key  # canonical key expressions
    assert zenoh.KeyExpr(keys.operators_alive_all("r")).includes(keys.operator_alive("r", "op_b"))
    assert not zenoh.KeyExpr(keys.operators_alive_all("r")).includes(keys.operator_alive("r2", "op_b"))


def test_keys_parse_back() -> None:
    assert keys.operator_from_alive("r", keys.operator_alive("r", "op_x")) == "op_x"
    assert keys.operator_from_alive("r", keys.operator_alive("other", "op_x")) is None
    assert keys.operator_from_alive("r", "multicas/r/operators/a/b/alive") is None
    assert keys.robot_from_records("r", keys.feedback_records("r", "robot_3")) == "robot_3"
    assert keys.robot_from_records("r", "multicas/r/feedback/a/b") is None
    assert keys.robot_from_records("r", "multicas/q/feedback/a") is None


@pytest.mark.parametrize(
    "bad", ["", "a/b", "a*", "**", "a?b", "a#b", "a$b", "a b", "tab\t", "@admin", "é\n", 7, None, "x" * 200]
)
def test_invalid_ids_are_rejected(bad: object) -> None:
    with pytest.raises(ConfigError, match="id"):
        keys.operator_feedback("run", bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="run id"):
        keys.discovery_step(bad)  # type: ignore[arg-type]


# --- configuration ----------------------------------------------------------------------------------
def test_config_disables_scouting_and_uses_only_the_given_endpoints() -> None:
    config = zenoh_config("peer", listen=["tcp/127.0.0.1:7447"], connect=["tcp/127.0.0.2:7448"], lease_s=2.0)
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.2:7448"]
    assert json.loads(config.get_json("transport/link/tx/lease")) == 2000
    empty = zenoh_config()
    assert json.loads(empty.get_json("listen/endpoints")) == []  # not the all-interfaces default
    assert json.loads(empty.get_json("connect/endpoints")) == []


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/0.0.0.0:7447",
        "tcp/10.0.0.1:7447",
        "tcp/192.168.1.2:7447",
        "tcp/128.0.0.1:7447",
        "tcp/[::1]:7447",
        "tcp/[::]:7447",
        "tcp/localhost:7447",
        "tcp/example.com:7447",
        "udp/127.0.0.1:7447",
        "tls/127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:99999",
        "tcp/127.0.0.1:x",
        "127.0.0.1:7447",
        "tcp/127.0.0.1:7447#iface=eth0",
        "tcp/127.0.0.1:7447?prio=1",
        "tcp/224.0.0.224:7446",
    ],
)
def test_non_loopback_or_malformed_endpoints_are_rejected(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="endpoint"):
        zenoh_config(listen=[endpoint])
    with pytest.raises(ConfigError, match="endpoint"):
        TransportConfig(mode="client", connect=(endpoint,))


def test_config_validation() -> None:
    assert parse_endpoint("tcp/127.1.2.3:0", listen=True) == ("tcp", "127.1.2.3", 0)
    with pytest.raises(ConfigError, match="port 0"):
        parse_endpoint("tcp/127.0.0.1:0", listen=False)
    with pytest.raises(ConfigError, match="mode"):
        TransportConfig(mode="broker")
    with pytest.raises(ConfigError, match="client mode needs"):
        TransportConfig(mode="client")
    with pytest.raises(ConfigError, match="not a string"):
        TransportConfig(listen="tcp/127.0.0.1:1")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="lease_s"):
        TransportConfig(lease_s=0)
    with pytest.raises(ConfigError, match="unknown option"):
        zenoh_config(scouting=True)  # type: ignore[arg-type]


def test_free_port_and_wait_until() -> None:
    port = free_port()
    assert 0 < port < 65536
    assert loopback_endpoint(port) == f"tcp/127.0.0.1:{port}"
    start = time.monotonic()
    assert wait_until(lambda: True, 5.0)
    assert not wait_until(lambda: False, 0.05)
    assert time.monotonic() - start < 1.0
    flag = threading.Timer(0.05, lambda: None)
    flag.start()
    assert wait_until(lambda: not flag.is_alive(), 5.0)


# --- sessions ---------------------------------------------------------------------------------------
@pytest.mark.zenoh
def test_peer_cluster_is_fully_meshed_without_a_router() -> None:
    with peer_cluster(3) as sessions:
        zids = [str(s.zid()) for s in sessions]
        for i, session in enumerate(sessions):
            assert {str(z) for z in session.info.peers_zid()} == set(zids) - {zids[i]}
            for link in session.info.links():
                assert link.src.startswith("tcp/127.0.0.1:")
                assert link.dst.startswith("tcp/127.0.0.1:")
        got: list[str] = []
        sub = sessions[2].declare_subscriber("multicas/t/feedback/*", lambda s: got.append(s.payload.to_string()))
        try:
            pub = sessions[1].declare_publisher(
                "multicas/t/feedback/x", congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert wait_until(lambda: bool(getattr(pub.matching_status, "matching", pub.matching_status)), 5.0)
            pub.put("hello")
            assert wait_until(lambda: got == ["hello"], 5.0)
            pub.undeclare()
        finally:
            sub.undeclare()
    assert all(s.is_closed() for s in sessions)
    with pytest.raises(ConfigError):
        peer_cluster(0).__enter__()


@pytest.mark.zenoh
def test_open_session_closes_and_wraps_errors() -> None:
    with open_session(TransportConfig(mode="peer")) as session:
        assert not session.is_closed()
    assert session.is_closed()
    port = free_port()  # nobody listens there: a client fails fast
    with (
        pytest.raises(TransportError, match="cannot open"),
        open_session(TransportConfig(mode="client", connect=(loopback_endpoint(port),), connect_timeout_s=0.2)),
    ):
        pass
    with open_session() as default:  # a peer that neither listens nor connects
        assert not default.is_closed()


@pytest.mark.zenoh
def test_router_process_routes_between_clients(credentials) -> None:
    port = free_port()
    endpoint = loopback_endpoint(port)
    args = ["-m", "multicas.transport.router", "--listen", endpoint, "--run", "rt", "--credentials", str(credentials)]
    with ServiceProcess(args) as router:
        table = load_credentials(credentials)
        config = TransportConfig(mode="client", connect=(endpoint,), auth=table.auth("rt", "operators"))
        client_config = TransportConfig(mode="client", connect=(endpoint,), auth=table.auth("rt", "agents"))
        with open_session(config) as server, open_session(client_config) as client:
            assert len(client.info.routers_zid()) == 1
            token = server.liveliness().declare_token(keys.operator_alive("rt", "op_a"))

            def answer(query: zenoh.Query) -> None:
                with query:
                    query.reply(
                        query.key_expr,
                        b'{"schema":1,"type":"feedback_answer","status":"ok",'
                        b'"signal":"approve","operator":"op_a","reason":""}',
                    )

            queryable = server.declare_queryable(keys.operator_feedback("rt", "op_a"), answer)
            with ZenohBackend(client, "rt", timeout_s=2.0) as backend:
                assert backend.wait_alive(["op_a"], 5.0)
                q = FeedbackQuery(run="rt", robot="robot_0", robot_index=0, episode=0, step=0, action="open", level=1)
                assert backend.ask("op_a", q).signal == "approve"
                queryable.undeclare()
                token.undeclare()
                assert backend.wait_gone(["op_a"], 5.0)
        assert router.stop() == 0
    assert any("ready: zenoh router" in line for line in router.lines)


def test_router_main_rejects_non_loopback(capsys) -> None:
    assert router_main(["--listen", "tcp/0.0.0.0:7447"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "outside 127.0.0.0/8" in err[0]


@pytest.mark.zenoh
def test_router_main_in_a_thread_stops_on_the_event(credentials) -> None:
    stop = threading.Event()
    codes: list[int] = []
    argv = ["--listen", loopback_endpoint(free_port()), "--run", "r", "--credentials", str(credentials)]
    thread = threading.Thread(target=lambda: codes.append(router_main(argv, stop=stop)))
    thread.start()
    stop.set()
    thread.join(10.0)
    assert codes == [0]


def test_service_process_reports_a_service_that_dies() -> None:
    with pytest.raises(TransportError, match="not ready"):
        ServiceProcess(["-m", "multicas.transport.router", "--listen", "tcp/8.8.8.8:7447"], ready_timeout_s=20.0)
