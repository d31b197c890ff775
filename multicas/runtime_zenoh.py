"""The run's wiring over real Zenoh sessions on loopback (the embedded default of ``multicas run``).

Three peer sessions in this process, fully meshed on 127.0.0.1 with scouting off:

* the **operators** session serves every operator of the pool (one queryable and one liveliness token
  each, :class:`operators.service.OperatorService`);
* the **discovery** session runs the shared discovery service: it subscribes to every robot's feedback
  records, stores them in SQLite (``feedback.sqlite``, idempotent by record id) and runs Algorithm 1
  when the robots ask for a step after an episode, replying (and publishing) the versioned feature update;
* the **robots** session carries the robots' side: feedback queries to the operators through
  :class:`operators.authority.PoolAuthority` with a :class:`~multicas.transport.operator_client.ZenohBackend`,
  one :class:`~multicas.transport.records.RecordPublisher` per robot, and the discovery client.

The answers' randomness is keyed on (seed, operator, robot, episode, step) and requests are made in a
fixed order, so a run over Zenoh gives exactly the metrics of the same run in memory.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from multicas.campus import Campus
from multicas.errors import TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import FeatureUpdate
from multicas.runtime import RunConfig, _Wiring

if TYPE_CHECKING:
    from operators.authority import PoolAuthority
    from operators.pool import OperatorPool

log = logging.getLogger(__name__)

#: How long one feedback query may take before it counts as "no approval".
QUERY_TIMEOUT_S = 2.0
#: How long a discovery step may take (a GA2M pass takes well under a second).
STEP_TIMEOUT_S = 120.0


class ZenohWiring(_Wiring):
    """Operators, discovery and robots on three peer sessions of one process (loopback only)."""

    def __init__(
        self,
        config: RunConfig,
        campus: Campus,
        pool: OperatorPool,
        run_name: str,
        answer_seed: int,
        discovery_seq: np.random.SeedSequence,
    ) -> None:
        from multicas.discovery_service import DiscoveryClient, DiscoveryService
        from multicas.store import FeedbackStore
        from multicas.transport.config import peer_cluster
        from multicas.transport.operator_client import ZenohBackend
        from operators.service import OperatorService

        self._stack = contextlib.ExitStack()
        self._answer_seed = answer_seed
        self._run_name = run_name
        try:
            if config.operators_at:
                disc_session, robot_session = self._open_external(config.operators_at)
            else:
                ops_session, disc_session, robot_session = self._stack.enter_context(peer_cluster(3))
                operators = OperatorService(ops_session, pool, run=run_name, seed=answer_seed)
                self._stack.callback(operators.close)
            self._robot_session = robot_session
            self._backend = ZenohBackend(robot_session, run_name, QUERY_TIMEOUT_S)
            self._stack.callback(self._backend.close)
            ids = list(getattr(pool, "ids", ()))
            if not self._backend.wait_alive(ids, timeout_s=10.0):
                where = config.operators_at or "in process"
                raise TransportError(f"operators {ids} of run {run_name!r} did not come alive over Zenoh ({where})")
            if config.out:
                Path(config.out).mkdir(parents=True, exist_ok=True)
                store_path = str(Path(config.out) / "feedback.sqlite")
            else:
                store_path = ":memory:"
            self.store = FeedbackStore(store_path)
            self._stack.callback(self.store.close)
            super().__init__(config, campus, pool, run_name, answer_seed, discovery_seq)
            on_step = self.shared.on_step if self.shared is not None else None
            self._service = DiscoveryService(
                disc_session, self.store, run=run_name, on_step=on_step, wait_timeout_s=STEP_TIMEOUT_S
            )
            self._stack.callback(self._service.close)
            self._client = DiscoveryClient(robot_session, run_name)
            self._stack.callback(self._client.close)
            if not self._client.wait_service(timeout_s=10.0):
                raise TransportError("the discovery service did not appear over Zenoh in time")
            # One publisher per robot, declared together so that their matching (a few hundred ms each
            # when waited for one by one at the first record) overlaps.
            from multicas.transport.records import RecordPublisher

            self._publishers = {
                f"robot_{i}": RecordPublisher(robot_session, run_name, f"robot_{i}") for i in range(config.robots)
            }
            for publisher in self._publishers.values():
                self._stack.callback(publisher.close)
            for robot, publisher in self._publishers.items():
                if not publisher.wait_matched(timeout_s=10.0):
                    raise TransportError(f"the discovery service did not subscribe to {robot}'s records in time")
        except BaseException:
            self._stack.close()
            raise
        self._closers.append(self._stack.close)

    def _open_external(self, endpoint: str) -> tuple[object, object]:
        """A discovery and a robots session; the robots' one also connects to the external operators."""
        from multicas.transport.config import TransportConfig, free_port, loopback_endpoint, open_raw, wait_connected

        disc_endpoint = loopback_endpoint(free_port())
        disc = open_raw(TransportConfig(listen=(disc_endpoint,)))
        self._stack.callback(disc.close)
        robots = open_raw(TransportConfig(connect=(disc_endpoint, endpoint)))
        self._stack.callback(robots.close)
        wait_connected(robots, [disc.zid()])
        return disc, robots

    def _make_authority(self, answer_seed: int) -> PoolAuthority:
        from operators.authority import PoolAuthority

        return PoolAuthority(self.pool, seed=answer_seed, backend=self._backend)

    def publish(self, record: FeedbackRecord) -> None:
        """Publish a record to the discovery service (reliable, congestion control BLOCK)."""
        self._publishers[record.robot].publish(record)
        super().publish(record)

    def _shared_step(self, episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        # The service waits until it has stored every record published so far, then runs Algorithm 1.
        return self._client.step(episode, expected_records=len(self.records), timeout_s=STEP_TIMEOUT_S)

    def discover(self, episode: int, agents: dict) -> list[dict[str, object]]:  # type: ignore[type-arg]
        """As in memory, but the shared step goes through the discovery service; other modes still flush."""
        if self.shared is None:
            # Keep the store in step with the run (and surface transport trouble) even without sharing.
            self._client.step(episode, expected_records=len(self.records), timeout_s=STEP_TIMEOUT_S)
        return super().discover(episode, agents)

    def save_records(self, path: Path) -> None:
        """The discovery service already stores every record durably in ``path``; copy only to another file."""
        if Path(self.store.path).resolve() == path.resolve():
            return
        super().save_records(path)
