"""Tests of multicas.transport.config: the loopback-only configuration, sessions, free ports and waiting."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from multicas.errors import ConfigError, TransportError
from multicas.transport import (
    TransportConfig,
    free_port,
    loopback_endpoint,
    open_session,
    peer_cluster,
    wait_until,
    zenoh_config,
)
from multicas.transport.config import parse_endpoint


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


def test_a_listen_endpoint_may_ask_for_any_free_port() -> None:
    assert parse_endpoint("tcp/127.1.2.3:0", listen=True) == ("tcp", "127.1.2.3", 0)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        pytest.param(lambda: parse_endpoint("tcp/127.0.0.1:0", listen=False), "port 0", id="connect-to-port-0"),
        pytest.param(lambda: TransportConfig(mode="broker"), "mode", id="unknown-mode"),
        pytest.param(lambda: TransportConfig(mode="client"), "client mode needs", id="client-without-connect"),
        pytest.param(
            lambda: TransportConfig(listen="tcp/127.0.0.1:1"),  # type: ignore[arg-type]
            "not a string",
            id="listen-is-a-string",
        ),
        pytest.param(lambda: TransportConfig(lease_s=0), "lease_s", id="lease-0"),
        pytest.param(lambda: zenoh_config(scouting=True), "unknown option", id="unknown-option"),  # type: ignore[arg-type]
    ],
)
def test_bad_settings_are_a_config_error(make: Callable[[], object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make()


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
def test_a_session_reaches_what_its_peers_declared_as_soon_as_it_is_open() -> None:
    """open() does not wait for the peers' initial declarations (it stalled 500 ms in a third of the opens
    on loopback); a put and a get issued at once still reach a subscriber and a queryable declared before."""
    assert json.loads(zenoh_config().get_json("open/return_conditions/declares")) is False
    endpoint = loopback_endpoint(free_port())
    heard = threading.Event()
    with open_session(TransportConfig(listen=(endpoint,))) as first:
        sub = first.declare_subscriber("multicas/t/early", lambda _: heard.set())
        queryable = first.declare_queryable("multicas/t/ask", lambda q: q.reply("multicas/t/ask", "yes"))
        try:
            with open_session(TransportConfig(connect=(endpoint,))) as second:
                replies = [r.ok.payload.to_string() for r in second.get("multicas/t/ask", timeout=2.0) if r.ok]
                second.put("multicas/t/early", "hello", congestion_control=zenoh.CongestionControl.BLOCK)
                assert replies == ["yes"]
                assert heard.wait(2.0)
        finally:
            sub.undeclare()
            queryable.undeclare()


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
