"""Tests of multicas.discovery.service: the discovery service over real Zenoh (loopback, scouting off)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from service_helpers import Algorithm, record

from multicas.discovery.client import DiscoveryClient, FeatureSubscriber
from multicas.discovery.messages import FeatureUpdate
from multicas.discovery.service import DiscoveryService
from multicas.errors import FeedbackTimeout, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import encode_record
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, keys
from multicas.transport.config import wait_until


# --- over Zenoh -------------------------------------------------------------------------------------
@pytest.mark.zenoh
def test_every_record_reaches_the_store_exactly_once(pair, run, tmp_path: Path) -> None:
    server, client = pair
    algorithm = Algorithm()
    records = [record(i, robot=f"robot_{i % 4}", run=run) for i in range(1000)]
    with (
        FeedbackStore(tmp_path / "f.sqlite") as store,
        DiscoveryService(server, store, run=run, on_step=algorithm) as service,
        DiscoveryClient(client, run) as discovery,
    ):
        publishers = {f"robot_{k}": RecordPublisher(client, run, f"robot_{k}") for k in range(4)}
        for r in records:
            publishers[r.robot].publish(r)
        publishers["robot_1"].publish(records[1])  # published twice: stored once
        update = discovery.step(0, expected_records=len(records), timeout_s=10.0)
        assert update is not None
        assert update.version == 1
        assert algorithm.calls == [(0, 1000)]
        assert store.count() == 1000
        assert {r.record_id for r in store.records()} == {r.record_id for r in records}
        by_robot = {k: [r for r in store.records() if r.robot == k] for k in publishers}
        assert all(v == [r for r in records if r.robot == k] for k, v in by_robot.items())  # per-robot order
        assert wait_until(lambda: service.stats()["received"] == 1001, 5.0)
        assert service.stats()["duplicates"] == 1
        assert service.stats()["bad_records"] == 0
        assert sum(p.published for p in publishers.values()) == 1001
        for p in publishers.values():
            p.close()


@pytest.mark.zenoh
def test_a_step_asked_ahead_runs_while_the_caller_works_and_answers_as_a_step(pair, run) -> None:
    """ask() sends the request and returns at once; the service runs the step (0.3 s here) meanwhile, so
    reading the reply after 0.4 s of other work waits no more; the update is the one step() gives."""
    server, client = pair
    algorithm = Algorithm()

    def slow(episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        time.sleep(0.3)
        return algorithm(episode, records)

    with (
        FeedbackStore(":memory:") as store,
        DiscoveryService(server, store, run=run, on_step=slow),
        DiscoveryClient(client, run) as discovery,
    ):
        with RecordPublisher(client, run, "robot_0") as publisher:
            publisher.publish_many(record(i, run=run) for i in range(10))
            assert publisher.flush(5.0)
        begun = time.monotonic()
        reply = discovery.ask(0, expected_records=10, timeout_s=10.0)
        assert time.monotonic() - begun < 0.2
        time.sleep(0.4)  # the caller's own work (the robots refitting)
        read = time.monotonic()
        update = reply()
        assert time.monotonic() - read < 0.15
        assert update is not None
        assert update.version == 1
        assert algorithm.calls == [(0, 10)]
        assert discovery.step(0, expected_records=10) == update  # the same step, from the service's cache


@pytest.mark.zenoh
def test_steps_updates_and_late_joiners(pair, run) -> None:
    server, client = pair
    algorithm = Algorithm()
    with (
        FeedbackStore(":memory:") as store,
        DiscoveryService(server, store, run=run, on_step=algorithm) as service,
        DiscoveryClient(client, run) as discovery,
        FeatureSubscriber(client, run) as early,
    ):
        assert discovery.wait_service(5.0)
        with RecordPublisher(client, run, "robot_0") as publisher:
            publisher.publish_many(record(i, run=run) for i in range(10))
        first = discovery.step(0, expected_records=10, timeout_s=10.0)
        assert first is not None
        assert early.wait_version(1, 5.0) == first
        assert discovery.step(0, expected_records=10) == first  # a retried step is served from cache
        assert discovery.step(1, expected_records=10) is None  # no_update
        second = discovery.step(2, expected_records=10)
        assert second is not None
        assert second.version == 2
        assert algorithm.calls == [(0, 10), (1, 0), (2, 0)]  # each step gets only the records new since the last
        assert early.wait_version(2, 5.0) == second
        with FeatureSubscriber(client, run) as late:  # joins after both updates were published
            assert late.wait_version(2, 5.0) == second
        assert service.last_update == second
        assert store.get_meta("feature_version") == "2"


@pytest.mark.zenoh
def test_bad_record_payloads_are_counted_and_do_not_stop_the_service(pair, run) -> None:
    server, client = pair
    good = json.loads(encode_record(record(1, run=run)))
    garbage = [
        np.random.default_rng(0).bytes(64),
        b"",
        b"{",
        json.dumps({**good, "schema": 7}).encode(),
        json.dumps({**good, "level": 0}).encode(),
        json.dumps({**good, "features": ["a"]}).encode(),
        json.dumps({**good, "robot": "robot_1"}).encode(),  # another robot's record on robot_0's stream
        b"{" + b" " * 200_000 + b"}",
    ]
    with FeedbackStore(":memory:") as store, DiscoveryService(server, store, run=run, on_step=None) as service:
        with RecordPublisher(client, run, "robot_0") as publisher:
            assert publisher.wait_matched()
            for i, payload in enumerate(garbage):
                client.put(
                    keys.feedback_records(run, "robot_0"), payload, congestion_control=zenoh.CongestionControl.BLOCK
                )
                publisher.publish(record(10 + i, run=run))
        assert service.wait_stored(len(garbage), 5.0)
        assert wait_until(lambda: service.stats()["bad_records"] == len(garbage), 5.0)
        assert service.stats()["received"] == 2 * len(garbage)
        assert store.count() == len(garbage)


@pytest.mark.zenoh
def test_restart_recovers_records_and_the_last_update(pair, run, tmp_path: Path) -> None:
    server, client = pair
    path = tmp_path / "f.sqlite"
    records = [record(i, robot="robot_2", run=run) for i in range(200)]
    with (
        FeedbackStore(path) as store,
        DiscoveryService(server, store, run=run, on_step=Algorithm()),
        RecordPublisher(client, run, "robot_2") as publisher,
        DiscoveryClient(client, run) as discovery,
    ):
        publisher.publish_many(records[:120])
        assert discovery.step(0, expected_records=120) is not None
    with FeedbackStore(path) as store, DiscoveryService(server, store, run=run, on_step=None) as service:
        assert store.count() == 120
        assert service.last_update is not None
        assert service.last_update.version == 1
        with RecordPublisher(client, run, "robot_2") as publisher, DiscoveryClient(client, run) as discovery:
            publisher.publish_many(records)  # replays the first 120
            assert discovery.step(1, expected_records=200) is None
        assert store.records() == records
        assert service.stats()["duplicates"] == 120


@pytest.mark.zenoh
def test_step_errors_are_replies_not_crashes(pair, run) -> None:
    server, client = pair

    def broken(episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        if episode == 5:
            raise ValueError("the model exploded")
        return None

    with (
        FeedbackStore(":memory:") as store,
        DiscoveryService(server, store, run=run, on_step=broken, wait_timeout_s=0.3) as service,
        DiscoveryClient(client, run) as discovery,
    ):
        with pytest.raises(TransportError, match=r"0 of 5 records stored after 0\.3 s"):
            discovery.step(0, expected_records=5, timeout_s=5.0)
        with pytest.raises(TransportError, match="on_step failed: ValueError: the model exploded"):
            discovery.step(5, expected_records=0)
        replies = list(client.get(keys.discovery_step(run), payload=b"garbage", timeout=2.0))
        assert replies[0].err is not None
        assert "not JSON" in replies[0].err.payload.to_string()
        assert discovery.step(6, expected_records=0) is None  # still serving
        assert service.stats()["bad_steps"] == 3
        assert service.stats()["steps"] == 1


@pytest.mark.zenoh
def test_closing_the_service_ends_a_waiting_step_promptly(pair, run) -> None:
    server, client = pair
    errors: list[Exception] = []
    with FeedbackStore(":memory:") as store, DiscoveryClient(client, run) as discovery:
        service = DiscoveryService(server, store, run=run, on_step=None, wait_timeout_s=30.0)
        assert discovery.wait_service(5.0)

        def ask() -> None:
            try:
                discovery.step(0, expected_records=10, timeout_s=20.0)
            except TransportError as err:
                errors.append(err)

        asker = threading.Thread(target=ask)
        asker.start()
        assert wait_until(lambda: service.stats()["pending_steps"] == 1, 5.0)
        start = time.monotonic()
        service.close()
        asker.join(10.0)
        assert time.monotonic() - start < 2.0
        assert len(errors) == 1
        assert "closing" in str(errors[0])


@pytest.mark.zenoh
def test_client_without_service_fails_fast_with_a_timeout(pair, run) -> None:
    _, client = pair
    with DiscoveryClient(client, run) as discovery:
        with pytest.raises(FeedbackTimeout, match="no discovery service"):
            discovery.step(0, expected_records=0, timeout_s=0.2)
        with pytest.raises(TransportError, match="no subscriber"):
            RecordPublisher(client, run, "robot_0", match_timeout_s=0.1).publish(record(0, run=run))


@pytest.mark.zenoh
def test_records_published_before_the_first_step_are_waited_for(pair, run) -> None:
    server, client = pair
    with (
        FeedbackStore(":memory:") as store,
        DiscoveryService(server, store, run=run, on_step=None),
        DiscoveryClient(client, run) as discovery,
        RecordPublisher(client, run, "robot_3") as publisher,
    ):
        publisher.wait_matched()
        records = [record(i, robot="robot_3", run=run) for i in range(300)]
        sender = threading.Thread(target=publisher.publish_many, args=(records,))
        sender.start()
        assert discovery.step(0, expected_records=300, timeout_s=10.0) is None
        sender.join()
        assert store.count() == 300


class _ClosingChannel:
    """A subscriber channel that the session closes while the writer collects a batch (as on SIGINT)."""

    def __init__(self, samples: list[str]) -> None:
        self.samples = samples

    def recv(self) -> str:
        if not self.samples:
            raise zenoh.ZError("channel is empty and closed")
        return self.samples.pop(0)

    def try_recv(self) -> str:
        return self.recv()


class _Undeclared:
    @property
    def handler(self) -> _ClosingChannel:
        raise zenoh.ZError("Undeclared subscriber")


def test_the_writer_ends_quietly_when_the_session_closes_under_it() -> None:
    # A closed channel or an undeclared subscriber is the end of the records, not a failure to restart
    # (which logged six errors and "giving up" on every interrupted run's stderr).
    stored: list[list[str]] = []
    service = DiscoveryService.__new__(DiscoveryService)
    service.batch_size = 10
    service._store_batch = stored.append  # type: ignore[method-assign]
    service._subscriber = type("Sub", (), {"handler": _ClosingChannel(["a", "b", "c"])})()
    service._write_loop()
    assert stored == [["a", "b", "c"]]  # the batch collected before the close is still stored
    service._subscriber = _Undeclared()
    service._write_loop()  # returns instead of raising
    assert stored == [["a", "b", "c"]]
