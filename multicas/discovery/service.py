"""The discovery service over Zenoh: records in, SQLite, a step queryable, feature updates out.

The algorithm itself (Algorithm 1) is a callback, ``on_step(episode, records) -> FeatureUpdate | None``;
this module only moves data::

    robots --RecordPublisher--> multicas/{run}/feedback/{robot} --> DiscoveryService --> FeedbackStore
    DiscoveryClient.step(episode, k) --get--> multicas/{run}/discovery/step
        (waits until the store holds >= k records, calls on_step, replies the FeatureUpdate or no_update)
    DiscoveryService --advanced publisher, cache--> multicas/{run}/discovery/features --> FeatureSubscriber

* Records arrive in a large FIFO channel that one writer thread drains, decodes (a fast path, then
  the full validator for anything unusual) and stores in batches (one SQLite transaction per
  batch), which is what makes >= 20,000 records/s possible. Bad payloads are logged (rate-limited)
  and counted, never fatal.
* Step queries are served by one worker thread (on_step may take seconds: a GA2M fit), never inside
  a Zenoh callback; each query is finalised with ``with query:`` (a query left open holds its
  caller until the caller's timeout).
  A repeated step request for the same episode gets the cached reply (a retried query is safe).
* Updates are published with an advanced publisher whose cache holds the last ``history`` updates, so a
  :class:`FeatureSubscriber` that joins late still gets them; the reply carries the same update.
  The latest update is also kept in the store's meta table (``feature_update``, ``feature_version``).

The messages are in :mod:`multicas.discovery.messages`.
"""

from __future__ import annotations

import logging
import queue
import sqlite3
import threading

import zenoh
from zenoh import ext

from multicas.discovery.core import OnStep, ServiceCore
from multicas.discovery.messages import STEP_KIND, DiscoveryStepRequest, FeatureUpdate
from multicas.errors import ConfigError, MulticasError, TransportError
from multicas.messages import decode_record, decode_record_row
from multicas.store import FeedbackStore
from multicas.transport import keys

log = logging.getLogger(__name__)


class DiscoveryService:
    """Serve one run's discovery over Zenoh (see the module docstring).

    Args:
        session: an open Zenoh session (not closed by this object).
        store: the feedback store (not closed by this object).
        run: the run id.
        on_step: the discovery algorithm; None stores records and always answers ``no_update``.
        wait_timeout_s: how long a step waits for its expected records.
        batch_size: at most this many records per SQLite transaction.
        channel_capacity: records buffered between Zenoh and the writer; when it is full the
            publishers block (CongestionControl.BLOCK), nothing is dropped.
        history: how many updates the features publisher keeps for late joiners.
    """

    def __init__(
        self,
        session: zenoh.Session,
        store: FeedbackStore,
        *,
        run: str,
        on_step: OnStep | None,
        wait_timeout_s: float = 10.0,
        batch_size: int = 4096,
        channel_capacity: int = 100_000,
        history: int = 64,
    ) -> None:
        if wait_timeout_s <= 0 or batch_size < 1 or history < 1 or channel_capacity < 1:
            raise ConfigError(
                "DiscoveryService: wait_timeout_s > 0, batch_size, channel_capacity and history >= 1 are required"
            )
        self.run = keys.validate_id(run, "run")
        self.core = ServiceCore(store, on_step)
        self.wait_timeout_s = float(wait_timeout_s)
        self.batch_size = int(batch_size)
        self._queries: queue.SimpleQueue[zenoh.Query | None] = queue.SimpleQueue()
        self._robots: dict[str, str | None] = {}
        self._closed = False
        self._writer = threading.Thread(target=self._write_loop, name=f"discovery-writer-{run}", daemon=True)
        self._stepper = threading.Thread(target=self._step_loop, name=f"discovery-step-{run}", daemon=True)
        self._stepper.start()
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
            self._writer.start()
            self._queryable = session.declare_queryable(keys.discovery_step(run), self._queries.put, complete=True)
        except zenoh.ZError as err:
            self._stop_threads()
            raise TransportError(f"discovery service for run {run}: declaration failed: {err}") from err
        log.info("discovery service for run %s serving (%d records in %s)", run, self.core.stored, store.path)

    # --- records -------------------------------------------------------------------------------
    def _write_loop(self) -> None:
        channel = self._subscriber.handler
        while True:
            try:
                first = channel.recv()
            except zenoh.ZError:  # closed by close(), after the buffered samples were drained
                return
            batch = [first]
            while len(batch) < self.batch_size:
                sample = channel.try_recv()
                if sample is None:
                    break
                batch.append(sample)
            rows = [
                row for row in (self._decode(str(s.key_expr), s.payload.to_bytes()) for s in batch) if row is not None
            ]
            try:
                self.core.ingest_rows(rows, received=len(batch))
            except (MulticasError, OSError, sqlite3.Error) as err:  # a store failure must not kill the writer
                log.error("storing %d records failed: %s", len(rows), err)

    def _decode(self, key: str, payload: bytes) -> tuple[object, ...] | None:
        robot = self._robots.get(key)
        if robot is None:
            robot = self._robots.setdefault(key, keys.robot_from_records(self.run, key))
        row = decode_record_row(payload, robot)
        if row is not None:
            return row
        try:
            record = decode_record(payload)
        except TransportError as err:
            self.core.count_bad(str(err))
            return None
        if record.robot != robot:
            self.core.count_bad(f"record {record.record_id} of robot {record.robot!r} on {key}")
            return None
        return record.to_row()

    def wait_stored(self, count: int, timeout_s: float = 5.0) -> bool:
        """Wait until the store holds at least ``count`` records; returns whether it does."""
        return self.core.wait_stored(count, timeout_s)

    # --- steps ---------------------------------------------------------------------------------
    def _step_loop(self) -> None:
        while True:
            query = self._queries.get()
            if query is None:
                return
            with query:
                self._serve_step(query)

    def _serve_step(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            if payload is None:
                raise TransportError(f"{STEP_KIND}: empty payload")
            request = DiscoveryStepRequest.from_json(payload.to_bytes())
            reply, update = self.core.step(request, self.wait_timeout_s)
        except TransportError as err:
            self.core.count_bad_step()
            log.warning("discovery step refused: %s", err)
            self._reply(query, str(err).encode("utf-8"), error=True)
            return
        if update is not None:
            try:
                self._publisher.put(reply)
            except zenoh.ZError as err:
                log.error("publishing feature update v%d failed: %s", update.version, err)
        self._reply(query, reply, error=False)

    def _reply(self, query: zenoh.Query, payload: bytes, *, error: bool) -> None:
        try:
            if error:
                query.reply_err(payload)
            else:
                query.reply(keys.discovery_step(self.run), payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as err:  # the client gave up (timeout) or the session is closing
            log.warning("could not reply to a discovery step query: %s", err)

    # --- lifecycle -----------------------------------------------------------------------------
    def stats(self) -> dict[str, int]:
        """Counters of the service (see :meth:`ServiceCore.stats`)."""
        return self.core.stats()

    @property
    def last_update(self) -> FeatureUpdate | None:
        """The latest FeatureUpdate (also after a restart: it is kept in the store's meta table)."""
        return self.core.last_update

    def _stop_threads(self) -> None:
        if self._writer.is_alive():  # ends once the closed channel is drained
            self._writer.join(timeout=10.0)
        self.core.cancel()
        self._queries.put(None)
        self._stepper.join(timeout=self.wait_timeout_s + 10.0)

    @staticmethod
    def _undeclare(entity: zenoh.Subscriber | zenoh.Queryable | ext.AdvancedPublisher) -> None:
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
        self._undeclare(self._subscriber)
        if self._writer.is_alive():  # ends once the closed channel is drained
            self._writer.join(timeout=10.0)
        self._undeclare(self._queryable)
        self._stop_threads()
        self._undeclare(self._publisher)

    def __enter__(self) -> DiscoveryService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
