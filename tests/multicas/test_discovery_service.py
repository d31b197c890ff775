"""Tests of the discovery service over real Zenoh (loopback, scouting off) and of the memory twin."""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from multicas.discovery.cli import main
from multicas.discovery.client import DiscoveryClient, FeatureSubscriber
from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, decode_step_reply, no_update_json
from multicas.discovery.service import DiscoveryService
from multicas.errors import FeedbackTimeout, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import RECORD_KIND, decode_record, decode_record_row, encode_message, encode_record
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, free_port, keys, loopback_endpoint, open_session, peer_pair
from multicas.transport.config import TransportConfig, wait_until
from multicas.transport.memory import (
    MemoryDiscoveryClient,
    MemoryDiscoveryService,
    MemoryFeatureSubscriber,
    MemoryHub,
    MemoryRecordPublisher,
)
from multicas.transport.process import ServiceProcess
from multicas.transport.security import load_credentials

_runs = itertools.count()
#: Complete feature values that fit every built-in campus (the CLI checks records against its campus).
DOOR = {
    "region": "b1",
    "size": "small",
    "color": "red",
    "mechanism": "push",
    "state": "closed",
    "time_of_day": "morning",
}
CROSSWALK = {"region": "r1", "visibility": "high", "street": "one_way", "traffic": "light", "time_of_day": "morning"}


def record(i: int, robot: str = "robot_0", run: str = "run") -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id(run, robot, i // 50, i),
        robot=robot,
        operator=f"op_{i % 3}",
        episode=i // 50,
        step=i % 50,
        action="open" if i % 2 else "cross",
        level=1 + i % 2,
        signal=("approve", "none")[i % 2] if i % 5 else ("disapprove", "override")[i % 2],
        features=DOOR | {"size": ("small", "large")[i // 2 % 2]} if i % 2 else CROSSWALK,
        run=run,
    )


class Algorithm:
    """A stand-in for Algorithm 1: accepts one feature after every episode with a disapproval."""

    def __init__(self) -> None:
        self.calls: list[tuple[int, int]] = []
        self.version = 0

    def __call__(self, episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        self.calls.append((episode, len(records)))
        if episode % 2:
            return None
        self.version += 1
        return FeatureUpdate(
            version=self.version, active={"door": ("region", "size")}, episode=episode, added=("size",)
        )


@pytest.fixture(scope="module")
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    with peer_pair() as sessions:
        yield sessions


@pytest.fixture
def run() -> str:
    return f"disc{next(_runs)}"


# --- pure helpers ---------------------------------------------------------------------------------
def test_step_request_and_replies_round_trip() -> None:
    request = DiscoveryStepRequest(episode=3, expected_records=120)
    assert json.loads(request.to_json()) == {
        "schema": 1,
        "type": "discovery_step",
        "episode": 3,
        "expected_records": 120,
    }
    assert DiscoveryStepRequest.from_json(request.to_json()) == request
    assert decode_step_reply(no_update_json(3)) is None
    update = FeatureUpdate(version=2, active={"door": ("region",)}, episode=3)
    assert decode_step_reply(update.to_json()) == update
    for bad in (b"", b"\xff\xfe", b"[]", b'{"schema": 1, "type": "what"}', b'{"schema": 2, "type": "no_update"}'):
        with pytest.raises(TransportError):
            decode_step_reply(bad)
    with pytest.raises(TransportError, match=">= 0"):
        DiscoveryStepRequest.from_json(b'{"schema": 1, "type": "discovery_step", "episode": -1, "expected_records": 0}')


def test_the_fast_record_encoder_is_byte_identical_to_the_generic_message_encoding() -> None:
    for i in range(50):
        r = record(i, robot=f"robot_{i % 4}")
        assert encode_record(r) == encode_message(RECORD_KIND, r.to_dict())


def test_fast_record_row_is_never_looser_than_the_full_decoder() -> None:
    rng = np.random.default_rng(1)
    base = json.loads(encode_record(record(7)))
    replacements: list[object] = [
        None,
        True,
        False,
        0,
        1,
        2,
        3,
        -1,
        1.5,
        "",
        "x",
        "approve",
        "none",
        [],
        {},
        {"a": 1},
        {"a": "b"},
        "robot_0",
        "robot_1",
    ]
    payloads = [encode_record(record(i)) for i in range(5)]
    for _ in range(600):
        data = dict(base)
        name = str(rng.choice([*base, "extra"]))
        choice = replacements[int(rng.integers(len(replacements)))]
        if rng.random() < 0.15:
            data.pop(name, None)
        else:
            data[name] = choice
        payloads.append(json.dumps(data).encode())
    payloads += [b"\xff", b"null", b"[]", b"{}", '{"schema": 1}'.encode("utf-16")]
    accepted = 0
    for payload in payloads:
        fast = decode_record_row(payload, "robot_0")
        try:
            full = decode_record(payload)
        except TransportError:
            assert fast is None, payload
            continue
        if fast is not None:
            accepted += 1
            assert fast == full.to_row()
            assert full.robot == "robot_0"
    assert accepted > 20
    assert decode_record_row(payloads[0], "robot_9") is None  # another robot's stream
    assert decode_record_row(payloads[0], None) is None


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


# --- the memory twin ------------------------------------------------------------------------------
@pytest.mark.zenoh
def test_memory_transport_behaves_like_zenoh(pair, run) -> None:
    server, client = pair
    records = [record(i, robot=f"robot_{i % 2}", run=run) for i in range(120)]
    results = []
    hub = MemoryHub()
    with FeedbackStore(":memory:") as store:
        algorithm = Algorithm()
        with MemoryDiscoveryService(hub, store, run=run, on_step=algorithm) as service:
            subscriber = MemoryFeatureSubscriber(hub, run)
            publishers = {k: MemoryRecordPublisher(hub, run, k) for k in ("robot_0", "robot_1")}
            client_m = MemoryDiscoveryClient(hub, run)
            updates = []
            for episode in range(3):
                for r in records[episode * 40 : (episode + 1) * 40]:
                    publishers[r.robot].publish(r)
                updates.append(client_m.step(episode, expected_records=(episode + 1) * 40))
            with pytest.raises(FeedbackTimeout):
                client_m.step(9, expected_records=10_000)
            late = MemoryFeatureSubscriber(hub, run)
            results.append(
                (updates, store.records(), algorithm.calls, subscriber.latest, late.latest, service.stats()["stored"])
            )
    run_z = f"{run}z"
    records_z = [record(i, robot=f"robot_{i % 2}", run=run) for i in range(120)]
    with FeedbackStore(":memory:") as store:
        algorithm = Algorithm()
        with (
            DiscoveryService(server, store, run=run_z, on_step=algorithm) as service,
            FeatureSubscriber(client, run_z) as subscriber,
            DiscoveryClient(client, run_z) as client_z,
        ):
            publishers_z = {k: RecordPublisher(client, run_z, k) for k in ("robot_0", "robot_1")}
            updates = []
            for episode in range(3):
                for r in records_z[episode * 40 : (episode + 1) * 40]:
                    publishers_z[r.robot].publish(r)
                updates.append(client_z.step(episode, expected_records=(episode + 1) * 40))
            with FeatureSubscriber(client, run_z) as late:
                late.wait_version(2, 5.0)
                subscriber.wait_version(2, 5.0)
                results.append(
                    (
                        updates,
                        store.records(),
                        algorithm.calls,
                        subscriber.latest,
                        late.latest,
                        service.stats()["stored"],
                    )
                )
            for p in publishers_z.values():
                p.close()
    assert results[0] == results[1]
    assert results[0][0][0] is not None
    with pytest.raises(TransportError, match="no discovery service"):
        MemoryRecordPublisher(hub, run, "robot_0").publish(records[0])


# --- the entry point ------------------------------------------------------------------------------
def test_main_rejects_bad_input(tmp_path: Path, capsys, credentials: Path) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_text("hello")
    assert (
        main(["--store", str(bad), "--run", "r", "--listen", "tcp/127.0.0.1:0", "--credentials", str(credentials)]) == 2
    )
    assert "not a SQLite database" in capsys.readouterr().err
    assert main(["--store", str(tmp_path / "f.sqlite"), "--run", "r", "--connect", "tcp/192.168.1.1:7447"]) == 2
    assert "outside 127.0.0.0/8" in capsys.readouterr().err
    assert bad.read_text() == "hello"


@pytest.mark.zenoh
def test_main_serves_in_a_thread_until_stopped(tmp_path: Path, credentials: Path) -> None:
    port = free_port()
    stop = threading.Event()
    codes: list[int] = []
    argv = ["--store", str(tmp_path / "f.sqlite"), "--run", "m", "--listen", loopback_endpoint(port)]
    argv += ["--credentials", str(credentials)]
    thread = threading.Thread(target=lambda: codes.append(main(argv, stop=stop)))
    thread.start()
    try:
        auth = load_credentials(credentials).auth("m", "agents")
        with (
            open_session(TransportConfig(connect=(loopback_endpoint(port),), auth=auth)) as session,
            DiscoveryClient(session, "m") as discovery,
            RecordPublisher(session, "m", "robot_0") as publisher,
        ):
            assert discovery.wait_service(10.0)
            publisher.publish(record(1, run="m"))
            assert discovery.step(0, expected_records=1) is None
    finally:
        stop.set()
        thread.join(10.0)
    assert codes == [0]
    with FeedbackStore(tmp_path / "f.sqlite") as store:
        assert store.count() == 1


@pytest.mark.zenoh
def test_main_as_a_process(tmp_path: Path, credentials: Path) -> None:
    port = free_port()
    with ServiceProcess(
        [
            "-m",
            "multicas.discovery.cli",
            "--store",
            str(tmp_path / "f.sqlite"),
            "--run",
            "p",
            "--listen",
            loopback_endpoint(port),
            "--credentials",
            str(credentials),
        ]
    ) as proc:
        auth = load_credentials(credentials).auth("p", "agents")
        with (
            open_session(TransportConfig(connect=(loopback_endpoint(port),), auth=auth)) as session,
            DiscoveryClient(session, "p") as discovery,
        ):
            assert discovery.step(0, expected_records=0, timeout_s=10.0) is None
        assert proc.stop() == 0


def test_a_feature_update_carries_what_its_discriminator_scored() -> None:
    import math

    result = {"obstacle": "door", "features": "size", "score": 0.5, "p_value": math.nan, "validation_rows": 8}
    update = FeatureUpdate(version=1, active={"door": ("region", "size")}, added=("size",), result=result)
    back = FeatureUpdate.from_json(update.to_json())
    assert back.result["score"] == 0.5
    assert back.result["validation_rows"] == 8
    assert math.isnan(float(back.result["p_value"]))  # a non-finite score travels as null
    for bad in ({"colour": "red"}, {"score": "high"}, {"validation_rows": 1.5}, []):
        message = json.loads(update.to_json())
        message["result"] = bad
        with pytest.raises(TransportError, match="result"):
            FeatureUpdate.from_json(json.dumps(message))
