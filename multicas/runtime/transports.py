"""How a run's pieces talk: in process ("memory") or over real Zenoh sessions on loopback ("zenoh").

A transport gives the run three things: a backend that reaches the operators (for the pool's
:class:`~operators.authority.PoolAuthority`), a way to publish the robots' feedback records, and a
discovery step after every episode that runs the shared engine's ``on_step`` on the records published
since the last step. Both transports give exactly the same metrics: the operators' answers are keyed on
(seed, operator, robot, episode, step) and requests are made in a fixed order.

Over Zenoh, three peer sessions in this process are fully meshed on 127.0.0.1 with scouting off: the
*operators* session serves every operator of the pool (one queryable and one liveliness token each),
the *discovery* session runs the discovery service (it stores every record in ``feedback.sqlite``,
idempotent by record id, and runs the step when the robots ask for it), and the *robots* session carries
the feedback queries, one record publisher per robot and the discovery client. With ``operators_at`` the
operators are served by another process (``multicas operators``) instead.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import zenoh

from multicas.discovery.client import DiscoveryClient
from multicas.discovery.core import OnStep
from multicas.discovery.messages import FeatureUpdate
from multicas.discovery.service import DiscoveryService
from multicas.errors import TransportError
from multicas.feedback import FeedbackRecord
from multicas.runtime.config import RunConfig
from multicas.store import MEMORY, FeedbackStore
from multicas.transport.config import (
    TransportConfig,
    free_port,
    loopback_endpoint,
    open_raw,
    peer_cluster,
    wait_connected,
)
from multicas.transport.operator_client import OperatorBackend, ZenohBackend
from multicas.transport.records import RecordPublisher
from operators.authority import InProcessBackend
from operators.pool import OperatorPool
from operators.service import OperatorService

log = logging.getLogger(__name__)

#: How long one feedback query may take before it counts as "no approval".
QUERY_TIMEOUT_S = 2.0
#: How long a discovery step may take (a GA2M pass takes well under a second).
STEP_TIMEOUT_S = 120.0
#: How long the pieces may take to find each other when the run starts.
START_TIMEOUT_S = 10.0


@dataclass(frozen=True, slots=True, kw_only=True)
class TransportSetup:
    """What a transport needs to start.

    Attributes:
        config: the run's configuration.
        pool: the operator pool.
        run_name: the run id in every key.
        answer_seed: the seed of the operators' answers.
        on_step: the shared discovery engine's step, or None (the run has no shared discovery; the step
            then only keeps the store in step with the run).
    """

    config: RunConfig
    pool: OperatorPool
    run_name: str
    answer_seed: int
    on_step: OnStep | None


class RunTransport(Protocol):
    """The run's side of a transport (see the module docstring)."""

    backend: OperatorBackend

    def publish(self, record: FeedbackRecord) -> None:
        """Hand one feedback record to the discovery service and its durable store."""
        ...

    def step(self, episode: int, published: int) -> FeatureUpdate | None:
        """Run the discovery step after ``episode`` once the ``published`` records so far are stored."""
        ...

    def save_records(self, records: Sequence[FeedbackRecord], path: Path) -> None:
        """Make ``path`` a durable SQLite copy of ``records`` (every record of the run)."""
        ...

    def close(self) -> None:
        """Release sessions and stores (idempotent)."""
        ...


class MemoryTransport:
    """Everything in process: the operators are called directly, the step is a function call."""

    def __init__(self, setup: TransportSetup) -> None:
        self.backend: OperatorBackend = InProcessBackend(setup.pool, setup.answer_seed)
        self._on_step = setup.on_step
        self._pending: list[FeedbackRecord] = []

    def publish(self, record: FeedbackRecord) -> None:
        """Keep the record for the next step."""
        self._pending.append(record)

    def step(self, episode: int, published: int) -> FeatureUpdate | None:
        """Run ``on_step`` on the records published since the last step."""
        records, self._pending = self._pending, []
        return None if self._on_step is None else self._on_step(episode, records)

    def save_records(self, records: Sequence[FeedbackRecord], path: Path) -> None:
        """Write every record to a SQLite store at ``path``."""
        with FeedbackStore(path) as store:
            store.add_many(records)

    def close(self) -> None:
        """Nothing to release."""


class ZenohTransport:
    """Operators, discovery and robots on three peer sessions of one process (loopback only).

    Raises:
        TransportError: a piece did not come up (operators, discovery service, record subscriptions).
    """

    def __init__(self, setup: TransportSetup) -> None:
        config, run = setup.config, setup.run_name
        self._stack = contextlib.ExitStack()
        try:
            if config.operators_at:
                discovery_session, robot_session = self._open_external(config.operators_at)
            else:
                operator_session, discovery_session, robot_session = self._stack.enter_context(peer_cluster(3))
                operators = OperatorService(operator_session, setup.pool, run=run, seed=setup.answer_seed)
                self._stack.callback(operators.close)
            backend = ZenohBackend(robot_session, run, QUERY_TIMEOUT_S)
            self._stack.callback(backend.close)
            self.backend: OperatorBackend = backend
            ids = list(setup.pool.ids)
            if not backend.wait_alive(ids, timeout_s=START_TIMEOUT_S):
                where = config.operators_at or "in process"
                raise TransportError(f"operators {ids} of run {run!r} did not come alive over Zenoh ({where})")
            if config.out:
                Path(config.out).mkdir(parents=True, exist_ok=True)
            self.store = FeedbackStore(Path(config.out) / "feedback.sqlite" if config.out else MEMORY)
            self._stack.callback(self.store.close)
            service = DiscoveryService(
                discovery_session, self.store, run=run, on_step=setup.on_step, wait_timeout_s=STEP_TIMEOUT_S
            )
            self._stack.callback(service.close)
            self._client = DiscoveryClient(robot_session, run)
            self._stack.callback(self._client.close)
            if not self._client.wait_service(timeout_s=START_TIMEOUT_S):
                raise TransportError("the discovery service did not appear over Zenoh in time")
            # One publisher per robot, declared together so that their matching (a few hundred ms each
            # when waited for one by one at the first record) overlaps.
            self._publishers = {
                f"robot_{i}": RecordPublisher(robot_session, run, f"robot_{i}") for i in range(config.robots)
            }
            for publisher in self._publishers.values():
                self._stack.callback(publisher.close)
            for robot, publisher in self._publishers.items():
                if not publisher.wait_matched(timeout_s=START_TIMEOUT_S):
                    raise TransportError(f"the discovery service did not subscribe to {robot}'s records in time")
        except BaseException:
            self._stack.close()
            raise

    def _open_external(self, endpoint: str) -> tuple[zenoh.Session, zenoh.Session]:
        """A discovery and a robots session; the robots' one also connects to the external operators."""
        discovery_endpoint = loopback_endpoint(free_port())
        discovery = open_raw(TransportConfig(listen=(discovery_endpoint,)))
        self._stack.callback(discovery.close)
        robots = open_raw(TransportConfig(connect=(discovery_endpoint, endpoint)))
        self._stack.callback(robots.close)
        wait_connected(robots, [discovery.zid()])
        return discovery, robots

    def publish(self, record: FeedbackRecord) -> None:
        """Publish a record to the discovery service (reliable, congestion control BLOCK)."""
        self._publishers[record.robot].publish(record)

    def step(self, episode: int, published: int) -> FeatureUpdate | None:
        """Ask the service for the step; it waits until it has stored every published record first."""
        return self._client.step(episode, expected_records=published, timeout_s=STEP_TIMEOUT_S)

    def save_records(self, records: Sequence[FeedbackRecord], path: Path) -> None:
        """The service stores every record durably already; write a copy only to another file."""
        if self.store.path != MEMORY and Path(self.store.path).resolve() == path.resolve():
            return
        with FeedbackStore(path) as store:
            store.add_many(records)

    def close(self) -> None:
        """Close sessions, the service and the store, newest first."""
        self._stack.close()


#: The transports a run can use, by the name ``--transport`` takes.
TRANSPORT_FACTORIES: dict[str, Callable[[TransportSetup], RunTransport]] = {
    "memory": MemoryTransport,
    "zenoh": ZenohTransport,
}
