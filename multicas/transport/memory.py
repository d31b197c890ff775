"""The in-memory transport: an in-process stand-in for the Zenoh record/discovery path.

For unit tests of logic and for ``transport="memory"`` runs only; real runs and integration tests use
Zenoh. A :class:`MemoryHub` plays the part of the Zenoh network, and each class mirrors its Zenoh
counterpart's interface with the hub in place of the session:

=============================  =============================================
Zenoh                          memory
=============================  =============================================
``RecordPublisher``            :class:`MemoryRecordPublisher`
``DiscoveryService``           :class:`MemoryDiscoveryService`
``DiscoveryClient``            :class:`MemoryDiscoveryClient`
``FeatureSubscriber``          :class:`MemoryFeatureSubscriber`
=============================  =============================================

Messages still go through their JSON encoding and validation, the store is the same
:class:`~multicas.store.FeedbackStore`, and the step rule is the same
:class:`~multicas.discovery.core.ServiceCore`, so both transports give the same results.
Delivery is synchronous: published records are buffered and stored (one transaction) when a step
runs, on :meth:`MemoryDiscoveryService.flush`, or on close.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

from multicas.discovery.core import OnStep, ServiceCore
from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, decode_step_reply
from multicas.errors import ConfigError, FeedbackTimeout, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import decode_record, encode_record
from multicas.store import FeedbackStore
from multicas.transport import keys


class MemoryHub:
    """The in-process "network": discovery services and feature subscribers by run."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._services: dict[str, MemoryDiscoveryService] = {}
        self._subscribers: dict[str, list[MemoryFeatureSubscriber]] = {}
        self._updates: dict[str, list[FeatureUpdate]] = {}

    def _service(self, run: str) -> MemoryDiscoveryService | None:
        with self._lock:
            return self._services.get(run)

    def _register(self, service: MemoryDiscoveryService) -> None:
        with self._lock:
            if service.run in self._services:
                raise ConfigError(f"a memory discovery service for run {service.run} exists already")
            self._services[service.run] = service

    def _unregister(self, service: MemoryDiscoveryService) -> None:
        with self._lock:
            if self._services.get(service.run) is service:
                del self._services[service.run]

    def _publish_update(self, run: str, update: FeatureUpdate, history: int) -> None:
        with self._lock:
            kept = self._updates.setdefault(run, [])
            kept.append(update)
            del kept[:-history]
            subscribers = list(self._subscribers.get(run, ()))
        for subscriber in subscribers:
            subscriber._deliver(update)

    def _subscribe(self, subscriber: MemoryFeatureSubscriber) -> list[FeatureUpdate]:
        with self._lock:
            self._subscribers.setdefault(subscriber.run, []).append(subscriber)
            return list(self._updates.get(subscriber.run, ()))

    def _unsubscribe(self, subscriber: MemoryFeatureSubscriber) -> None:
        with self._lock:
            subs = self._subscribers.get(subscriber.run, [])
            if subscriber in subs:
                subs.remove(subscriber)


class MemoryRecordPublisher:
    """In-memory counterpart of :class:`multicas.transport.records.RecordPublisher`."""

    def __init__(self, hub: MemoryHub, run: str, robot: str) -> None:
        self.run = keys.validate_id(run, "run")
        self.robot = keys.validate_id(robot, "robot")
        self.key = keys.feedback_records(run, robot)
        self.published = 0
        self._hub = hub

    def publish(self, record: FeedbackRecord) -> None:
        """Hand one record to the run's discovery service.

        Raises:
            TransportError: wrong robot, or no discovery service for the run.
        """
        if record.robot != self.robot:
            raise TransportError(f"record {record.record_id} of robot {record.robot!r} published on {self.key}")
        service = self._hub._service(self.run)
        if service is None:
            raise TransportError(f"no discovery service for run {self.run} (memory transport)")
        service._receive(self.key, encode_record(record))
        self.published += 1

    def publish_many(self, records: Iterable[FeedbackRecord]) -> int:
        """Publish several records in order; returns how many."""
        n = 0
        for record in records:
            self.publish(record)
            n += 1
        return n

    def wait_matched(self, timeout_s: float | None = None) -> bool:
        """Whether the run has a discovery service (no waiting needed in memory)."""
        return self._hub._service(self.run) is not None

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> MemoryRecordPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MemoryDiscoveryService:
    """In-memory counterpart of :class:`multicas.discovery.service.DiscoveryService`."""

    def __init__(
        self, hub: MemoryHub, store: FeedbackStore, *, run: str, on_step: OnStep | None, history: int = 64
    ) -> None:
        self.run = keys.validate_id(run, "run")
        self.core = ServiceCore(store, on_step)
        self.history = int(history)
        self._hub = hub
        self._pending: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        hub._register(self)

    def _receive(self, key: str, payload: bytes) -> None:
        with self._lock:
            self._pending.append((key, payload))

    def flush(self, timeout_s: float = 0.0) -> bool:
        """Store every buffered record now; returns True."""
        with self._lock:
            pending, self._pending = self._pending, []
        records: list[FeedbackRecord] = []
        for key, payload in pending:
            try:
                record = decode_record(payload)
            except TransportError as err:
                self.core.count_bad(str(err))
                continue
            if record.robot != keys.robot_from_records(self.run, key):
                self.core.count_bad(f"record {record.record_id} of robot {record.robot!r} on {key}")
                continue
            records.append(record)
        self.core.ingest(records)
        return True

    def _step(self, request: DiscoveryStepRequest) -> bytes:
        self.flush()
        payload, update = self.core.step(request, wait_timeout_s=0.0)
        if update is not None:
            self._hub._publish_update(self.run, update, self.history)
        return payload

    def stats(self) -> dict[str, int]:
        """Counters of the service (see :meth:`ServiceCore.stats`)."""
        return self.core.stats()

    @property
    def last_update(self) -> FeatureUpdate | None:
        """The latest FeatureUpdate."""
        return self.core.last_update

    def close(self) -> None:
        """Store pending records and leave the hub (idempotent; the store stays open)."""
        self.flush()
        self._hub._unregister(self)

    def __enter__(self) -> MemoryDiscoveryService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MemoryDiscoveryClient:
    """In-memory counterpart of :class:`multicas.discovery.client.DiscoveryClient`."""

    def __init__(self, hub: MemoryHub, run: str) -> None:
        self.run = keys.validate_id(run, "run")
        self._hub = hub

    def wait_service(self, timeout_s: float = 0.0) -> bool:
        """Whether the run has a discovery service."""
        return self._hub._service(self.run) is not None

    def step(self, episode: int, expected_records: int, timeout_s: float = 60.0) -> FeatureUpdate | None:
        """Run a discovery step synchronously (same semantics and errors as over Zenoh)."""
        request = DiscoveryStepRequest(episode=episode, expected_records=expected_records)
        service = self._hub._service(self.run)
        if service is None:
            raise FeedbackTimeout(f"no discovery service for run {self.run} (memory transport)")
        return decode_step_reply(service._step(request))

    def close(self) -> None:
        """Nothing to release."""

    def __enter__(self) -> MemoryDiscoveryClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MemoryFeatureSubscriber:
    """In-memory counterpart of :class:`multicas.discovery.client.FeatureSubscriber`."""

    def __init__(self, hub: MemoryHub, run: str, *, on_update: Callable[[FeatureUpdate], None] | None = None) -> None:
        self.run = keys.validate_id(run, "run")
        self.bad = 0
        self._latest: FeatureUpdate | None = None
        self._on_update = on_update
        self._hub = hub
        for update in hub._subscribe(self):
            self._deliver(update)

    def _deliver(self, update: FeatureUpdate) -> None:
        update = FeatureUpdate.from_json(update.to_json())
        if self._latest is not None and update.version <= self._latest.version:
            return
        self._latest = update
        if self._on_update is not None:
            self._on_update(update)

    @property
    def latest(self) -> FeatureUpdate | None:
        """The newest update seen (highest version), or None."""
        return self._latest

    @property
    def version(self) -> int:
        """The newest version seen, -1 if none."""
        return -1 if self._latest is None else self._latest.version

    def wait_version(self, version: int, timeout_s: float = 0.0) -> FeatureUpdate | None:
        """The latest update if its version is at least ``version`` (delivery is synchronous)."""
        latest = self._latest
        return latest if latest is not None and latest.version >= version else None

    def close(self) -> None:
        """Stop receiving updates."""
        self._hub._unsubscribe(self)

    def __enter__(self) -> MemoryFeatureSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
