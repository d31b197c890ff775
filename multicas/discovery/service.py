"""The discovery service over Zenoh: records in, SQLite, acknowledgements, a step queryable, feature updates out.

The algorithm itself (Algorithm 1) is a callback, ``on_step(episode, records) -> FeatureUpdate | None``;
this module only moves data::

    robots --RecordPublisher--> multicas/{run}/feedback/{robot} --> DiscoveryService --> FeedbackStore
    DiscoveryService --record_ack--> multicas/{run}/acks/{robot} --> RecordPublisher (forgets, or resends)
    DiscoveryClient.step(episode, k) --get--> multicas/{run}/discovery/step
        (ready once the store holds >= k records: calls on_step, replies the FeatureUpdate or no_update)
    DiscoveryService --advanced publisher, cache--> multicas/{run}/discovery/features --> FeatureSubscriber
    multicas/{run}/discovery/alive (liveliness), multicas/{run}/status/discovery/{instance} (health)

* Records arrive in a large FIFO channel that one writer thread drains, decodes (a fast path, then
  the full validator for anything unusual; both total, both check the record against the campus's
  :class:`~multicas.validation.RecordRules`) and stores in batches (one SQLite transaction per
  batch). After each commit it acknowledges every stream the batch touched
  (:mod:`multicas.transport.acks`), so publishers resend what never arrived. Bad payloads are
  logged (rate-limited), counted and acknowledged as rejected, never stored and never fatal.
* Step queries are served by one worker thread (on_step may take seconds: a GA2M fit), never inside
  a Zenoh callback. A request waits for its records without blocking the worker: the worker keeps up
  to ``max_pending_steps`` requests and answers each as soon as its records are stored, or with an
  error naming what is missing when its ``wait_timeout_s`` runs out. Each query is finalised with
  ``with query:``. A repeated step request for the same episode gets the cached reply.
* Both workers run under a :class:`~multicas.transport.supervisor.Supervisor`: a failure is logged,
  counted and the worker restarted; a worker that keeps failing makes the service *fatal* (its
  liveliness token is withdrawn and ``on_fatal`` is called, so a process can exit non-zero).
* Updates are published with an advanced publisher whose cache holds the last ``history`` updates, so a
  :class:`FeatureSubscriber` that joins late still gets them; the reply carries the same update.
  The latest update is also kept in the store's meta table (``feature_update``, ``feature_version``).
"""

from __future__ import annotations

import logging
import queue
import sqlite3
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh
from zenoh import ext

from multicas.discovery.core import OnStep, ServiceCore
from multicas.discovery.messages import STEP_KIND, DiscoveryStepRequest, FeatureUpdate
from multicas.errors import ConfigError, MulticasError, TransportError
from multicas.messages import decode_record, decode_record_row
from multicas.store import FeedbackStore
from multicas.transport import keys
from multicas.transport.acks import AckTracker, parse_attachment
from multicas.transport.status import HealthEndpoint
from multicas.transport.supervisor import Supervisor
from multicas.validation import RecordRules

log = logging.getLogger(__name__)

_WAKE = object()  # records were stored: look at the waiting steps again
_STORE_ATTEMPTS = 5


@dataclass(slots=True)
class _Pending:
    query: zenoh.Query
    request: DiscoveryStepRequest
    since: float
    deadline: float


class DiscoveryService:
    """Serve one run's discovery over Zenoh (see the module docstring).

    Args:
        session: an open Zenoh session (not closed by this object).
        store: the feedback store (not closed by this object).
        run: the run id.
        on_step: the discovery algorithm; None stores records and always answers ``no_update``.
        rules: the campus's record rules (records that do not fit are rejected); None checks shapes only.
        wait_timeout_s: how long a step waits for its expected records.
        batch_size: at most this many records per SQLite transaction.
        channel_capacity: records buffered between Zenoh and the writer; when it is full the
            publishers block (CongestionControl.BLOCK), nothing is dropped.
        history: how many updates the features publisher keeps for late joiners.
        skip_stored: see :class:`~multicas.discovery.core.ServiceCore`.
        on_fatal: called once with the reason when a worker cannot recover.
        instance: the instance name in the status key.
        max_pending_steps: step requests that may wait for their records at the same time.
    """

    def __init__(
        self,
        session: zenoh.Session,
        store: FeedbackStore,
        *,
        run: str,
        on_step: OnStep | None,
        rules: RecordRules | None = None,
        wait_timeout_s: float = 10.0,
        batch_size: int = 4096,
        channel_capacity: int = 100_000,
        history: int = 64,
        skip_stored: bool = False,
        on_fatal: Callable[[str], None] | None = None,
        instance: str = "shared",
        max_pending_steps: int = 32,
    ) -> None:
        if wait_timeout_s <= 0 or min(batch_size, history, channel_capacity, max_pending_steps) < 1:
            raise ConfigError(
                "DiscoveryService: wait_timeout_s > 0, batch_size, channel_capacity, history and "
                "max_pending_steps >= 1 are required"
            )
        self.run = keys.validate_id(run, "run")
        self.core = ServiceCore(store, on_step, rules=rules, skip_stored=skip_stored)
        self.rules = rules
        self.wait_timeout_s = float(wait_timeout_s)
        self.batch_size = int(batch_size)
        self.max_pending_steps = int(max_pending_steps)
        self.acks = AckTracker()
        self.acks_sent = 0
        self._session = session
        self._on_fatal = on_fatal
        self._queries: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._pending: list[_Pending] = []
        self._robots: dict[str, str | None] = {}
        self._ack_publishers: dict[str, zenoh.Publisher] = {}
        self._closed = False
        self._health: HealthEndpoint | None = None
        self.supervisor = Supervisor(f"discovery-{run}", on_fatal=self._fatal)
        self.supervisor.start("step", self._step_loop)
        try:
            self._publisher = ext.declare_advanced_publisher(
                session,
                keys.discovery_features(run),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                cache=ext.CacheConfig(max_samples=history),
                sample_miss_detection=ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0),
                publisher_detection=True,
            )
            # A FIFO channel drained by the writer thread, not a callback: one Python thread fewer
            # fighting for the GIL per record (35k vs 22k records/s measured). The writer always drains
            # it: an undrained channel would stall every other callback of the session.
            self._subscriber = session.declare_subscriber(
                keys.feedback_records_all(run), zenoh.handlers.FifoChannel(channel_capacity)
            )
            self.supervisor.start("writer", self._write_loop)
            self._queryable = session.declare_queryable(keys.discovery_step(run), self._queries.put, complete=True)
            # Last: a publisher that sees the token resends what is unacknowledged, so everything must be up.
            self._health = HealthEndpoint(
                session, run, "discovery", instance, self._status, alive_key=keys.discovery_alive(run)
            )
        except (zenoh.ZError, TransportError) as err:
            self._stop_threads()
            raise TransportError(f"discovery service for run {run}: declaration failed: {err}") from err
        log.info("discovery service for run %s serving (%d records in %s)", run, self.core.stored, store.path)

    # --- records -------------------------------------------------------------------------------
    def _write_loop(self) -> None:
        # The channel closes (and the subscriber is undeclared) only when the session closes: then every
        # buffered sample has been received and there is nothing left to restart for, whichever call of
        # the loop notices first (a SIGINT closes the session while a batch is being collected).
        try:
            channel = self._subscriber.handler
        except zenoh.ZError:
            return
        while True:
            try:
                first = channel.recv()
            except zenoh.ZError:
                return
            batch = [first]
            closed = False
            while len(batch) < self.batch_size:
                try:
                    sample = channel.try_recv()
                except zenoh.ZError:
                    closed = True
                    break
                if sample is None:
                    break
                batch.append(sample)
            self._store_batch(batch)
            if closed:
                return

    def _store_batch(self, batch: list[zenoh.Sample]) -> None:
        rows: list[tuple[object, ...]] = []
        marks: list[tuple[str | None, tuple[str, int, int] | None, int | None, str | None]] = []
        for sample in batch:
            key = str(sample.key_expr)
            attachment = sample.attachment
            mark = parse_attachment(None if attachment is None else attachment.to_bytes())
            robot = self._robot_of(key)
            row, reason = self._decode(robot, key, sample.payload.to_bytes())
            if row is None:
                marks.append((robot, mark, None, reason))
            else:
                marks.append((robot, mark, len(rows), None))
                rows.append(row)
        _, refused = self._ingest(rows, len(batch))
        refused_at = dict(refused)
        touched: list[str] = []
        for robot, mark, index, rejected in marks:
            if robot is None or mark is None:
                continue
            if index is not None and index in refused_at:
                rejected = refused_at[index]
            self.acks.processed(robot, mark[0], mark[1], mark[2], rejected)
            touched.append(mark[0])
        self._publish_acks(touched)
        if self._pending:
            self._queries.put(_WAKE)

    def _ingest(self, rows: list[tuple[object, ...]], received: int) -> tuple[int, list[tuple[int, str]]]:
        """Store a batch, retrying failures of the database; raises once it keeps failing."""
        delay, attempt = 0.05, 1
        while True:
            try:
                return self.core.ingest_checked(rows, received=received)
            except (MulticasError, OSError, sqlite3.Error) as err:
                if attempt >= _STORE_ATTEMPTS:
                    raise TransportError(f"storing {len(rows)} records failed {attempt} times: {err}") from err
                log.warning("storing %d records failed (attempt %d): %s", len(rows), attempt, err)
            time.sleep(delay)
            delay, attempt = delay * 2, attempt + 1

    def _robot_of(self, key: str) -> str | None:
        robot = self._robots.get(key)
        if robot is None and key not in self._robots:
            if len(self._robots) > 10_000:
                self._robots.clear()
            robot = keys.robot_from_records(self.run, key)
            try:
                robot = None if robot is None else keys.validate_id(robot, "robot")
            except ConfigError:
                robot = None
            self._robots[key] = robot
        return robot

    def _decode(self, robot: str | None, key: str, payload: bytes) -> tuple[tuple[object, ...] | None, str]:
        """(the store row, "") or (None, the reason the record was rejected; already counted)."""
        row = decode_record_row(payload, robot, self.rules)
        if row is not None:
            return row, ""
        try:
            record = decode_record(payload, self.rules)
        except TransportError as err:
            reason = str(err)
        else:
            if record.robot == robot and record.run in ("", self.run):
                return record.to_row(), ""
            reason = f"record {record.record_id} of robot {record.robot!r}, run {record.run!r} on {key}"
        self.core.count_bad(reason)
        return None, reason

    def _publish_acks(self, streams: list[str]) -> None:
        for robot, ack in self.acks.acks(streams):
            publisher = self._ack_publishers.get(robot)
            try:
                if publisher is None and len(self._ack_publishers) < 4096:
                    publisher = self._ack_publishers[robot] = self._session.declare_publisher(
                        keys.record_acks(self.run, robot), congestion_control=zenoh.CongestionControl.DROP
                    )
                if publisher is None:
                    self._session.put(keys.record_acks(self.run, robot), ack.to_json())
                else:
                    publisher.put(ack.to_json())
                self.acks_sent += 1
            except zenoh.ZError as err:  # the robots resend: a lost acknowledgement only costs a resend
                log.debug("acknowledging %s failed: %s", robot, err)

    def wait_stored(self, count: int, timeout_s: float = 5.0) -> bool:
        """Wait until the store holds at least ``count`` records; returns whether it does."""
        return self.core.wait_stored(count, timeout_s)

    # --- steps ---------------------------------------------------------------------------------
    def _step_loop(self) -> None:
        while True:
            now = time.monotonic()
            timeout = min((p.deadline for p in self._pending), default=now + 3600.0) - now
            try:
                item = self._queries.get(timeout=max(timeout, 0.0))
            except queue.Empty:
                item = _WAKE
            if item is None:
                for pending in self._pending:
                    self._reply(pending.query, b"discovery step: the service is closing", error=True)
                self._pending.clear()
                return
            if isinstance(item, zenoh.Query):
                self._accept(item)
            self._serve_ready()

    def _accept(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            if payload is None:
                raise TransportError(f"{STEP_KIND}: empty payload")
            request = DiscoveryStepRequest.from_json(payload.to_bytes())
            if len(self._pending) >= self.max_pending_steps:
                raise TransportError(f"{STEP_KIND}: {len(self._pending)} step requests are waiting already")
        except TransportError as err:
            self.core.count_bad_step()
            log.warning("discovery step refused: %s", err)
            self._reply(query, str(err).encode("utf-8"), error=True)
            return
        now = time.monotonic()
        self._pending.append(_Pending(query, request, now, now + self.wait_timeout_s))

    def _serve_ready(self) -> None:
        for pending in list(self._pending):
            if self.core.ready(pending.request):
                self._pending.remove(pending)
                self._serve(pending)
            elif time.monotonic() >= pending.deadline:
                self._pending.remove(pending)
                self.core.count_bad_step()
                reason = self.core.shortfall(pending.request, self.wait_timeout_s)
                gaps = self.acks.gaps()
                if gaps:
                    reason += "; missing: " + ", ".join(
                        f"{robot} seq {a}-{b}" for robot, ranges in sorted(gaps.items()) for a, b in ranges[:3]
                    )
                log.warning("%s", reason)
                self._reply(pending.query, reason.encode("utf-8"), error=True)

    def _serve(self, pending: _Pending) -> None:
        try:
            reply, update = self.core.run_step(pending.request)
        except TransportError as err:
            self.core.count_bad_step()
            self._reply(pending.query, str(err).encode("utf-8"), error=True)
            return
        if update is not None:
            try:
                self._publisher.put(reply)
            except zenoh.ZError as err:
                log.error("publishing feature update v%d failed: %s", update.version, err)
        self._reply(pending.query, reply, error=False)

    def _reply(self, query: zenoh.Query, payload: bytes, *, error: bool) -> None:
        with query:
            try:
                if error:
                    query.reply_err(payload)
                else:
                    query.reply(keys.discovery_step(self.run), payload, encoding=zenoh.Encoding.APPLICATION_JSON)
            except zenoh.ZError as err:  # the client gave up (timeout) or the session is closing
                log.warning("could not reply to a discovery step query: %s", err)

    # --- health and lifecycle ------------------------------------------------------------------
    def _fatal(self, reason: str) -> None:
        if self._health is not None:
            self._health.withdraw()
        if self._on_fatal is not None:
            self._on_fatal(reason)

    @property
    def fatal(self) -> str | None:
        """Why the service gave up, or None while it is healthy."""
        return self.supervisor.fatal

    def _status(self) -> tuple[bool, str | None, dict[str, int], dict[str, dict[str, object]]]:
        return self.supervisor.healthy, self.supervisor.fatal, self.stats(), self.supervisor.workers()

    def stats(self) -> dict[str, int]:
        """Counters of the service: :meth:`ServiceCore.stats`, plus acks sent, streams, waiting steps, restarts."""
        counters = self.core.stats()
        counters["acks_sent"] = self.acks_sent
        counters["streams"] = len(self.acks)
        counters["pending_steps"] = len(self._pending)
        counters["worker_restarts"] = self.supervisor.restarts()
        return counters

    @property
    def last_update(self) -> FeatureUpdate | None:
        """The latest FeatureUpdate (also after a restart: it is kept in the store's meta table)."""
        return self.core.last_update

    def _stop_threads(self) -> None:
        self.supervisor.join(timeout_s=10.0, names=("writer",))  # ends once the closed channel is drained
        self.supervisor.stopping()
        self.core.cancel()
        self._queries.put(None)
        self.supervisor.join(timeout_s=self.wait_timeout_s + 10.0)

    @staticmethod
    def _undeclare(entity: zenoh.Subscriber | zenoh.Queryable | zenoh.Publisher | ext.AdvancedPublisher) -> None:
        try:
            entity.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclare failed: %s", err)

    def close(self) -> None:
        """Stop serving: buffered records are stored and a running step finishes first (idempotent;
        the session and the store stay open)."""
        if self._closed:
            return
        self._closed = True
        if self._health is not None:
            self._health.close()
        self._undeclare(self._subscriber)  # the writer ends once the closed channel is drained
        self._undeclare(self._queryable)
        self._stop_threads()
        for publisher in self._ack_publishers.values():
            self._undeclare(publisher)
        self._undeclare(self._publisher)

    def __enter__(self) -> DiscoveryService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
