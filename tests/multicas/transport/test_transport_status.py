"""Tests of multicas.transport.status: the service_status message, and HealthEndpoint / query_status over real
Zenoh peers on loopback (scouting off, the ``pair`` fixture of tests/multicas/conftest.py)."""

from __future__ import annotations

import json
from types import MappingProxyType

import pytest
import zenoh

from multicas.errors import TransportError
from multicas.messages import encode_message
from multicas.transport import keys
from multicas.transport.config import wait_until
from multicas.transport.status import STATUS_KIND, HealthEndpoint, decode_status, encode_status, query_status

WORKERS = {"writer": {"alive": True, "restarts": 0}, "step": {"alive": False, "restarts": 3}}


def status_body(**change: object) -> dict[str, object]:
    body: dict[str, object] = {
        "service": "discovery",
        "instance": "shared",
        "healthy": True,
        "fatal": None,
        "counters": {"stored": 120},
        "workers": WORKERS,
    }
    body.update(change)
    return body


# --- the message ------------------------------------------------------------------------------------
def test_a_status_round_trips_with_every_field() -> None:
    payload = encode_status("discovery", "shared", False, "writer failed", {"stored": 120, "bad": 0}, WORKERS)
    data = decode_status(payload)
    assert data["type"] == STATUS_KIND
    assert (data["service"], data["instance"], data["healthy"], data["fatal"]) == (
        "discovery",
        "shared",
        False,
        "writer failed",
    )
    assert data["counters"] == {"stored": 120, "bad": 0}
    assert data["workers"] == WORKERS
    assert decode_status(payload.decode("utf-8")) == data
    assert decode_status(encode_status("operators", "z1", True, None, {}, {}))["fatal"] is None


def test_encode_status_copies_mappings_of_any_kind() -> None:
    counters, workers = MappingProxyType({"a": 1}), {"w": MappingProxyType({"alive": True})}
    data = decode_status(encode_status("s", "i", True, None, counters, workers))
    assert (data["counters"], data["workers"]) == ({"a": 1}, {"w": {"alive": True}})


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"service": 3}, "field 'service' has the wrong type int"),
        ({"instance": None}, "wrong type NoneType"),
        ({"healthy": 1}, "field 'healthy' has the wrong type int"),
        ({"healthy": "yes"}, "wrong type str"),
        ({"counters": [1, 2]}, "field 'counters' has the wrong type list"),
        ({"counters": {"stored": 1.5}}, "counters must be integers"),
        ({"counters": {"stored": True}}, "counters must be integers"),
        ({"counters": {"stored": "12"}}, "counters must be integers"),
        ({"workers": {"writer": True}}, "workers must be objects"),
        ({"workers": []}, "field 'workers' has the wrong type list"),
        ({"fatal": 5}, "fatal must be a string or null"),
        ({"fatal": ["a"]}, "fatal must be a string or null"),
    ],
)
def test_bad_statuses_are_refused_with_the_reason(change: dict[str, object], message: str) -> None:
    with pytest.raises(TransportError, match=message):
        decode_status(encode_message(STATUS_KIND, status_body(**change)))


@pytest.mark.parametrize("missing", ["service", "instance", "healthy", "counters", "workers"])
def test_a_status_missing_a_field_is_refused(missing: str) -> None:
    body = {k: v for k, v in status_body().items() if k != missing}
    with pytest.raises(TransportError, match=f"missing field '{missing}'"):
        decode_status(encode_message(STATUS_KIND, body))


def test_other_messages_and_garbage_are_no_status() -> None:
    for payload in (b"", b"not json", b"[]", json.dumps({**status_body(), "schema": 9}).encode()):
        with pytest.raises(TransportError):
            decode_status(payload)
    with pytest.raises(TransportError, match="message type is 'record_ack'"):
        decode_status(encode_message("record_ack", status_body()))


# --- over Zenoh -------------------------------------------------------------------------------------
class Provider:
    """A service's health that the test changes between queries."""

    def __init__(self) -> None:
        self.healthy, self.fatal, self.stored, self.calls = True, None, 0, 0
        self.fail = False

    def __call__(self) -> tuple[bool, str | None, dict[str, int], dict[str, dict[str, object]]]:
        self.calls += 1
        if self.fail:
            raise RuntimeError("the counters are broken")
        return self.healthy, self.fatal, {"stored": self.stored}, {"writer": {"alive": self.healthy, "restarts": 0}}


def alive_tokens(session: zenoh.Session, key: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=2.0) if r.ok is not None]


@pytest.mark.zenoh
def test_query_status_reads_the_current_counters_of_a_service(pair, run) -> None:
    server, client = pair
    provider = Provider()
    endpoint = HealthEndpoint(server, run, "discovery", "shared", provider)
    try:
        assert endpoint.key == keys.status(run, "discovery", "shared")
        assert wait_until(lambda: len(query_status(client, run, timeout_s=1.0)) == 1, 5.0)
        provider.stored = 42
        (status,) = query_status(client, run)
        assert status["service"] == "discovery"
        assert status["instance"] == "shared"
        assert status["healthy"] is True
        assert status["fatal"] is None
        assert status["counters"] == {"stored": 42}  # the provider is asked at every query
        provider.healthy, provider.fatal = False, "writer failed 6 times"
        (status,) = query_status(client, run)
        assert (status["healthy"], status["fatal"]) == (False, "writer failed 6 times")
        assert status["workers"] == {"writer": {"alive": False, "restarts": 0}}
        assert decode_status(endpoint.payload()) == status
    finally:
        endpoint.close()
    assert query_status(client, run, timeout_s=0.5) == []


@pytest.mark.zenoh
def test_query_status_asks_every_service_of_the_run_and_only_of_that_run(pair, run) -> None:
    server, client = pair
    endpoints = [
        HealthEndpoint(server, run, "discovery", "shared", Provider()),
        HealthEndpoint(client, run, "operators", "z1", Provider()),  # a service on the asking session answers too
        HealthEndpoint(server, f"{run}x", "discovery", "shared", Provider()),
    ]
    try:
        assert wait_until(lambda: len(query_status(client, run, timeout_s=1.0)) == 2, 5.0)
        statuses = query_status(client, run)
        assert sorted((s["service"], s["instance"]) for s in statuses) == [("discovery", "shared"), ("operators", "z1")]
        assert [s["service"] for s in query_status(server, f"{run}x")] == ["discovery"]
    finally:
        for endpoint in endpoints:
            endpoint.close()


@pytest.mark.zenoh
def test_a_failing_provider_or_a_bad_reply_is_skipped_and_the_endpoint_keeps_answering(pair, run) -> None:
    server, client = pair
    provider = Provider()
    endpoint = HealthEndpoint(server, run, "discovery", "shared", provider)

    def garbage(query: zenoh.Query) -> None:
        with query:
            query.reply(keys.status(run, "rogue", "r1"), b'{"schema": 1, "type": "service_status"}')

    rogue = server.declare_queryable(keys.status(run, "rogue", "r1"), garbage, complete=True)
    try:
        assert wait_until(lambda: len(query_status(client, run, timeout_s=1.0)) == 1, 5.0)  # the rogue is skipped
        provider.fail = True
        replies = list(client.get(endpoint.key, timeout=2.0))
        assert len(replies) == 1
        assert replies[0].err is not None
        assert replies[0].err.payload.to_string() == "status failed: RuntimeError"
        assert query_status(client, run) == []
        provider.fail = False
        assert [s["counters"] for s in query_status(client, run)] == [{"stored": 0}]
    finally:
        rogue.undeclare()
        endpoint.close()


@pytest.mark.zenoh
def test_the_liveliness_token_is_declared_and_withdrawn(pair, run) -> None:
    server, client = pair
    alive = keys.discovery_alive(run)
    endpoint = HealthEndpoint(server, run, "discovery", "shared", Provider(), alive_key=alive)
    try:
        assert wait_until(lambda: alive_tokens(client, alive) == [alive], 5.0)
        endpoint.withdraw()
        assert wait_until(lambda: alive_tokens(client, alive) == [], 5.0)
        endpoint.withdraw()  # idempotent
        assert len(query_status(client, run)) == 1  # a service that gave up still reports why
    finally:
        endpoint.close()
        endpoint.close()  # idempotent too
    assert query_status(client, run, timeout_s=0.5) == []


@pytest.mark.zenoh
def test_without_an_alive_key_no_token_is_declared(pair, run) -> None:
    server, client = pair
    with_token = HealthEndpoint(server, run, "operators", "a", Provider(), alive_key=keys.operator_alive(run, "op_a"))
    without = HealthEndpoint(server, run, "operators", "b", Provider())
    try:
        assert wait_until(lambda: len(alive_tokens(client, keys.operators_alive_all(run))) == 1, 5.0)
        assert alive_tokens(client, keys.operators_alive_all(run)) == [keys.operator_alive(run, "op_a")]
    finally:
        with_token.close()
        without.close()


@pytest.mark.zenoh
def test_a_declaration_zenoh_refuses_is_a_transport_error(run) -> None:
    from multicas.transport.config import open_session

    with open_session() as session:
        session.close()
        with pytest.raises(TransportError, match=r"declaring .* failed"):
            HealthEndpoint(session, run, "discovery", "shared", Provider())
        with pytest.raises(TransportError, match=f"status query for run {run} failed"):
            query_status(session, run)
