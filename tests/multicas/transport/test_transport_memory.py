"""Tests of multicas.transport.memory: the in-memory twin of the discovery service behaves exactly like Zenoh."""

from __future__ import annotations

import pytest
from service_helpers import Algorithm, record

from multicas.discovery.client import DiscoveryClient, FeatureSubscriber
from multicas.discovery.service import DiscoveryService
from multicas.errors import FeedbackTimeout, TransportError
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher
from multicas.transport.memory import (
    MemoryDiscoveryClient,
    MemoryDiscoveryService,
    MemoryFeatureSubscriber,
    MemoryHub,
    MemoryRecordPublisher,
)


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
