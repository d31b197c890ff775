"""Tests of multicas.transport.router: the loopback-only Zenoh router, as a process and in a thread."""

from __future__ import annotations

import threading

import pytest
import zenoh

from multicas.messages import FeedbackQuery
from multicas.transport import (
    TransportConfig,
    ZenohBackend,
    free_port,
    keys,
    loopback_endpoint,
    open_session,
)
from multicas.transport.process import ServiceProcess
from multicas.transport.router import router_main
from multicas.transport.security import load_credentials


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
