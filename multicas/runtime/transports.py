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

Records are durable once an episode is over: the step first waits until the store acknowledged every
record published so far (over Zenoh: the publishers' outboxes are empty, resending what went missing;
in memory: the episode's records are written to ``feedback.sqlite``), and fails with a one-line
reason naming what is missing otherwise. Records are checked against the campus before they are stored.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import zenoh

from multicas.campus import Campus
from multicas.discovery.client import DiscoveryClient
from multicas.discovery.core import OnStep
from multicas.discovery.messages import FeatureUpdate
from multicas.discovery.service import DiscoveryService
from multicas.errors import ServiceFailure, TransportError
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
from multicas.transport.security import (
    CREDENTIALS_FILE,
    Auth,
    Credentials,
    generate_credentials,
    identities,
    load_credentials,
    warn_insecure,
)
from multicas.validation import RecordRules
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
        campus: the run's campus (records are checked against it).
        pool: the operator pool.
        run_name: the run id in every key.
        answer_seed: the seed of the operators' answers.
        on_step: the shared discovery engine's step, or None (the run has no shared discovery; the step
            then only keeps the store in step with the run).
        resumed: the engine already holds the records in the store (a resumed run).
    """

    config: RunConfig
    campus: Campus
    pool: OperatorPool
    run_name: str
    answer_seed: int
    on_step: OnStep | None
    resumed: bool = False

    def credentials(self, stack: contextlib.ExitStack) -> Credentials | None:
        """The run's credentials: ``--credentials``, the run folder's (made fresh, 0600), or None if insecure.

        A run that writes no files keeps fresh credentials in a private temporary folder, removed on close.
        """
        config = self.config
        if config.insecure:
            warn_insecure(f"run {self.run_name}")
            return None
        if config.credentials:
            return load_credentials(config.credentials)
        if config.out:
            path = Path(config.out) / CREDENTIALS_FILE
            if self.resumed and path.exists():
                return load_credentials(path)
            return generate_credentials(path, identities(config.robots), overwrite=True)
        folder = tempfile.mkdtemp(prefix="multicas-credentials-")
        stack.callback(shutil.rmtree, folder, True)
        return generate_credentials(Path(folder) / CREDENTIALS_FILE, identities(config.robots))

    @property
    def store_path(self) -> str:
        """``feedback.sqlite`` in the output folder, or an in-memory store when the run writes no files."""
        return str(Path(self.config.out) / "feedback.sqlite") if self.config.out else MEMORY


class RunTransport(Protocol):
    """The run's side of a transport (see the module docstring)."""

    backend: OperatorBackend

    def publish(self, record: FeedbackRecord) -> None:
        """Hand one feedback record to the discovery service and its durable store."""
        ...

    def step(self, episode: int, published: int) -> FeatureUpdate | None:
        """Run the discovery step after ``episode`` once the ``published`` records so far are stored."""
        ...

    def ask_step(self, episode: int, published: int) -> Callable[[], FeatureUpdate | None]:
        """:meth:`step` in two halves: ask for it now, and return what gives its update (the run fits the fleet
        meanwhile). ``step(e, n)`` is ``ask_step(e, n)()``."""
        ...

    def close(self) -> None:
        """Release sessions and stores (idempotent)."""
        ...


class MemoryTransport:
    """Everything in process: the operators are called directly, the step is a function call."""

    def __init__(self, setup: TransportSetup) -> None:
        self.backend: OperatorBackend = InProcessBackend(setup.pool, setup.answer_seed)
        self._on_step = setup.on_step
        self._rules = RecordRules.for_campus(setup.campus)
        self._pending: list[FeedbackRecord] = []
        self.store = FeedbackStore(setup.store_path) if setup.config.out else None

    def publish(self, record: FeedbackRecord) -> None:
        """Keep the record for the next step (checked against the campus, as the Zenoh service does)."""
        self._pending.append(self._rules.check(record))

    def step(self, episode: int, published: int) -> FeatureUpdate | None:
        """Store the records published since the last step, then run ``on_step`` on them."""
        records, self._pending = self._pending, []
        if self.store is not None:
            self.store.add_many(records)
        return None if self._on_step is None else self._on_step(episode, records)

    def ask_step(self, episode: int, published: int) -> Callable[[], FeatureUpdate | None]:
        """The step runs when its update is read (in process there is nothing to overlap)."""
        return functools.partial(self.step, episode, published)

    def close(self) -> None:
        """Close the store."""
        if self.store is not None:
            self.store.close()


class ZenohTransport:
    """Operators, discovery and robots on three peer sessions of one process (loopback only).

    Raises:
        TransportError: a piece did not come up (operators, discovery service, record subscriptions).
    """

    def __init__(self, setup: TransportSetup) -> None:
        config, run = setup.config, setup.run_name
        self._stack = contextlib.ExitStack()
        try:
            credentials = setup.credentials(self._stack)

            def auth(role: str) -> Auth | None:
                return None if credentials is None else credentials.auth(run, role)

            operator_session: zenoh.Session | None = None
            discovery_session: zenoh.Session | None = None
            if config.discovery_at:
                operator_session, robot_session = self._open_remote_discovery(config, auth)
            elif config.operators_at:
                discovery_session, robot_session = self._open_external(
                    config.operators_at, auth("discovery"), auth("agents")
                )
            else:
                auths = [auth("operators"), auth("discovery"), auth("agents")]
                operator_session, discovery_session, robot_session = self._stack.enter_context(
                    peer_cluster(3, auths=auths)
                )
            if operator_session is not None:
                operators = OperatorService(operator_session, setup.pool, run=run, seed=setup.answer_seed)
                self._stack.callback(operators.close)
            backend = ZenohBackend(robot_session, run, QUERY_TIMEOUT_S)
            self._stack.callback(backend.close)
            self.backend: OperatorBackend = backend
            ids = list(setup.pool.ids)
            if not backend.wait_alive(ids, timeout_s=START_TIMEOUT_S):
                where = config.operators_at or "in process"
                raise TransportError(f"operators {ids} of run {run!r} did not come alive over Zenoh ({where})")
            self.store = FeedbackStore(setup.store_path)
            self._stack.callback(self.store.close)
            self.service: DiscoveryService | None = None
            self._unstored: list[FeedbackRecord] = []
            if discovery_session is not None:
                self.service = DiscoveryService(
                    discovery_session,
                    self.store,
                    run=run,
                    on_step=setup.on_step,
                    rules=RecordRules.for_campus(setup.campus),
                    wait_timeout_s=STEP_TIMEOUT_S,
                    skip_stored=setup.resumed,
                )
                self._stack.callback(self.service.close)
            self._client = DiscoveryClient(robot_session, run)
            self._stack.callback(self._client.close)
            if not self._client.wait_service(timeout_s=START_TIMEOUT_S):
                where = config.discovery_at or "in process"
                raise TransportError(
                    f"the discovery service of run {run!r} did not appear over Zenoh in time ({where})"
                )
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

    def _open_external(
        self, endpoint: str, discovery_auth: Auth | None, robots_auth: Auth | None
    ) -> tuple[zenoh.Session, zenoh.Session]:
        """A discovery and a robots session; the robots' one also connects to the external operators."""
        discovery_endpoint = loopback_endpoint(free_port())
        discovery = open_raw(TransportConfig(listen=(discovery_endpoint,), auth=discovery_auth))
        self._stack.callback(discovery.close)
        robots = open_raw(TransportConfig(connect=(discovery_endpoint, endpoint), auth=robots_auth))
        self._stack.callback(robots.close)
        wait_connected(robots, [discovery.zid()])
        return discovery, robots

    def _open_remote_discovery(
        self, config: RunConfig, auth: Callable[[str], Auth | None]
    ) -> tuple[zenoh.Session | None, zenoh.Session]:
        """An operators session (unless they are external too) and a robots session that reaches both."""
        endpoints = [config.discovery_at]
        operators = None
        if config.operators_at:
            endpoints.append(config.operators_at)
        else:
            operators_endpoint = loopback_endpoint(free_port())
            operators = open_raw(TransportConfig(listen=(operators_endpoint,), auth=auth("operators")))
            self._stack.callback(operators.close)
            endpoints.append(operators_endpoint)
        robots = open_raw(TransportConfig(connect=tuple(dict.fromkeys(endpoints)), auth=auth("agents")))
        self._stack.callback(robots.close)
        if operators is not None:
            wait_connected(robots, [operators.zid()])
        return operators, robots

    def publish(self, record: FeedbackRecord) -> None:
        """Publish a record to the discovery service (reliable, congestion control BLOCK)."""
        self._publishers[record.robot].publish(record)
        if self.service is None:  # the external service stores it; the run folder keeps its own copy
            self._unstored.append(record)

    def step(self, episode: int, published: int) -> FeatureUpdate | None:
        """Wait until the store acknowledged every record (resending what went missing), then ask for the step.

        Raises:
            ServiceFailure: the discovery service gave up. TransportError: records stayed unacknowledged
                or were rejected (the message names them), or the step failed.
        """
        return self._ask_step(episode, published)()

    def ask_step(self, episode: int, published: int) -> Callable[[], FeatureUpdate | None]:
        """:meth:`step` in two halves: the records' acknowledgements are waited for and the step is asked
        now; the returned function waits for the service's reply. Raises as :meth:`step`.

        With the discovery service in this process the step is asked only when its update is read: asked
        ahead, the service's thread would compete with the run's for the GIL (the default run over Zenoh
        measured 21-35% over memory that way, 16% without)."""
        if self.service is not None:
            return functools.partial(self.step, episode, published)
        return self._ask_step(episode, published)

    def _ask_step(self, episode: int, published: int) -> Callable[[], FeatureUpdate | None]:
        if self.service is not None and self.service.fatal is not None:
            raise ServiceFailure(f"the discovery service gave up: {self.service.fatal}")
        deadline = time.monotonic() + STEP_TIMEOUT_S
        for publisher in self._publishers.values():
            if not publisher.flush(max(deadline - time.monotonic(), 0.0)):
                missing = "; ".join(m for m in (p.missing() for p in self._publishers.values()) if m)
                raise TransportError(
                    f"the store did not acknowledge every record within {STEP_TIMEOUT_S:g} s: {missing}"
                )
        rejected = [f"{p.robot}: {p.rejected} ({p.reject_reason})" for p in self._publishers.values() if p.rejected]
        if rejected:
            raise TransportError(f"the discovery service rejected records: {'; '.join(rejected)}")
        reply = self._client.ask(episode, expected_records=published, timeout_s=max(deadline - time.monotonic(), 1.0))

        def update() -> FeatureUpdate | None:
            got = reply()
            records, self._unstored = self._unstored, []
            self.store.add_many(records)
            return got

        return update

    def close(self) -> None:
        """Close sessions, the service and the store, newest first."""
        self._stack.close()


#: The transports a run can use, by the name ``--transport`` takes.
TRANSPORT_FACTORIES: dict[str, Callable[[TransportSetup], RunTransport]] = {
    "memory": MemoryTransport,
    "zenoh": ZenohTransport,
}
