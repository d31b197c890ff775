"""The shared discovery service's transport shell: records in, SQLite, a step queryable, updates out.

The algorithm itself (Algorithm 1) is a callback, ``on_step(episode, records) -> FeatureUpdate | None``;
this module only moves data (architecture.md section 4)::

    robots --RecordPublisher--> multicas/{run}/feedback/{robot} --> DiscoveryService --> FeedbackStore
    DiscoveryClient.step(episode, k) --get--> multicas/{run}/discovery/step
        (waits until the store holds >= k records, calls on_step, replies the FeatureUpdate or no_update)
    DiscoveryService --advanced publisher, cache--> multicas/{run}/discovery/features --> FeatureSubscriber

* Records arrive in a large FIFO channel that one writer thread drains, decodes (a fast path, then
  the full validator for anything unusual) and stores in batches (one SQLite transaction per
  batch), which is what makes >= 20,000 records/s possible. Bad payloads are logged (rate-limited)
  and counted, never fatal.
* Step queries are served by one worker thread (on_step may take seconds: a GA2M fit), never inside
  a Zenoh callback; each query is finalised with ``with query:`` (the query-finalisation pitfall).
  A repeated step request for the same episode gets the cached reply (a retried query is safe).
* Updates are published with an advanced publisher whose cache holds the last ``history`` updates, so a
  :class:`FeatureSubscriber` that joins late still gets them; the reply carries the same update.
  The latest update is also kept in the store's meta table (``feature_update``, ``feature_version``).

Step request: ``{"schema": 1, "type": "discovery_step", "episode": n, "expected_records": k}``.
Replies: a ``feature_update`` message, or ``{"schema": 1, "type": "no_update", "episode": n}``, or
``reply_err`` with a reason (bad request, fewer than k records within the deadline, on_step failed).
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sqlite3
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh
from zenoh import ext

from multicas.errors import ConfigError, FeedbackTimeout, MulticasError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import (
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    FeatureUpdate,
    decode_message,
    encode_message,
    message_field,
    record_from_json,
)
from multicas.store import FeedbackStore, record_row
from multicas.transport import keys
from multicas.transport.config import add_zenoh_arguments, config_from_args, open_session, wait_until
from multicas.transport.process import run_service, service_parser, wait_stopped
from multicas.types import Signal

log = logging.getLogger(__name__)

#: The algorithm: ``on_step(episode, records)`` gets the records stored since its previous call (every
#: stored record on the first call, e.g. after a restart, so a restarted service recovers the whole log),
#: in arrival order, and returns a FeatureUpdate or None. Reading only the new rows keeps a step O(new).
OnStep = Callable[[int, list[FeedbackRecord]], FeatureUpdate | None]
STEP_KIND = "discovery_step"
NO_UPDATE_KIND = "no_update"
_BAD_LOG_FIRST = 10
_BAD_LOG_EVERY = 1000


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscoveryStepRequest:
    """Run discovery after ``episode`` once the store holds ``expected_records`` records."""

    episode: int
    expected_records: int

    def __post_init__(self) -> None:
        if self.episode < 0 or self.expected_records < 0:
            raise TransportError(f"{STEP_KIND}: episode and expected_records must be >= 0")

    def to_json(self) -> bytes:
        """Encode as JSON bytes."""
        return encode_message(STEP_KIND, {"episode": self.episode, "expected_records": self.expected_records})

    @classmethod
    def from_json(cls, payload: bytes | str) -> DiscoveryStepRequest:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, STEP_KIND)
        return cls(
            episode=message_field(data, STEP_KIND, "episode", int),
            expected_records=message_field(data, STEP_KIND, "expected_records", int),
        )


def no_update_json(episode: int) -> bytes:
    """The reply of a step that accepted no new feature."""
    return encode_message(NO_UPDATE_KIND, {"episode": episode})


def decode_step_reply(payload: bytes | str) -> FeatureUpdate | None:
    """A step reply: the FeatureUpdate, or None for ``no_update``; raises TransportError if malformed."""
    try:
        kind = json.loads(payload).get("type") if payload else None
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
        raise TransportError(f"discovery reply: not a JSON object ({err})") from err
    if kind == NO_UPDATE_KIND:
        decode_message(payload, NO_UPDATE_KIND)
        return None
    return FeatureUpdate.from_json(payload)


_VALID_SIGNALS = frozenset(s.value for s in Signal)
_STR_FIELDS = ("record_id", "operator", "action", "signal")
_INT_FIELDS = ("episode", "step", "level")


def fast_record_row(payload: bytes, robot: str | None) -> tuple[object, ...] | None:
    """The store row of a well-formed record payload from ``robot``'s stream, or None.

    About twice as fast as ``record_row(record_from_json(payload))`` (it builds no FeedbackRecord),
    which the >= 20,000 records/s target needs. It is stricter, never looser: whatever it accepts,
    :func:`multicas.messages.record_from_json` accepts with the same row (a test checks this on
    mutated payloads); on None the caller runs the full decoder, which also gives the reason.
    """
    if robot is None or len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        data = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    if type(data) is not dict or data.get("schema") != SCHEMA_VERSION or data.get("type") != "feedback_record":
        return None
    for name in _STR_FIELDS:
        if type(data.get(name)) is not str:
            return None
    for name in _INT_FIELDS:
        if type(data.get(name)) is not int:
            return None
    features, run = data.get("features"), data.get("run", "")
    if data.get("robot") != robot or type(run) is not str or type(features) is not dict:
        return None
    if data["level"] not in (1, 2) or data["signal"] not in _VALID_SIGNALS:
        return None
    for value in features.values():
        if type(value) is not str:  # keys of a JSON object are always strings
            return None
    return (
        data["record_id"],
        run,
        robot,
        data["operator"],
        data["episode"],
        data["step"],
        data["action"],
        data["level"],
        data["signal"],
        json.dumps(features, separators=(",", ":")),
    )


class DiscoveryCore:
    """Transport-independent part of the service: idempotent ingest, the step rule, the reply cache.

    Shared by :class:`DiscoveryService` (Zenoh) and :class:`multicas.transport.memory.MemoryDiscoveryService`.
    """

    def __init__(self, store: FeedbackStore, on_step: OnStep | None) -> None:
        self.store = store
        self.on_step = on_step
        self.stored = store.count()
        self.received = 0
        self.duplicates = 0
        self.bad_records = 0
        self.steps = 0
        self.bad_steps = 0
        self._cond = threading.Condition()
        self._closing = False
        self._cache: tuple[int, bytes, FeatureUpdate | None] | None = None
        self._step_lock = threading.Lock()
        #: How many stored records on_step has been handed: each step passes only the newer ones.
        self.handed = 0
        saved = store.get_meta("feature_update")
        self.last_update: FeatureUpdate | None = FeatureUpdate.from_json(saved) if saved else None

    def ingest(self, records: Sequence[FeedbackRecord]) -> int:
        """Store records (idempotent) and wake step waiters; returns how many were new."""
        return self.ingest_rows([record_row(r) for r in records])

    def ingest_rows(self, records: Sequence[tuple[object, ...]], *, received: int | None = None) -> int:
        """Store rows built by :func:`record_row` / :func:`fast_record_row`; returns how many were new.

        ``received``: how many payloads these rows came from (bad ones were counted already).
        """
        new = self.store.add_rows(records) if records else 0
        with self._cond:
            self.received += len(records) if received is None else received
            self.duplicates += len(records) - new
            self.stored += new
            self._cond.notify_all()
        return new

    def count_bad(self, reason: str) -> None:
        """Count (and, rate-limited, log) a record payload that could not be decoded."""
        with self._cond:
            self.bad_records += 1
            n = self.bad_records
        if n <= _BAD_LOG_FIRST or n % _BAD_LOG_EVERY == 0:
            log.warning("bad feedback record payload #%d: %s", n, reason)

    def wait_stored(self, expected: int, timeout_s: float) -> bool:
        """Wait until the store holds at least ``expected`` records (False at once when closing)."""
        with self._cond:
            self._cond.wait_for(lambda: self.stored >= expected or self._closing, timeout=timeout_s)
            return self.stored >= expected

    @property
    def stepping(self) -> bool:
        """Whether a step is running (or waiting for its records) right now."""
        return self._step_lock.locked()

    def cancel(self) -> None:
        """Wake every waiting step: the service is closing."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()

    def step(self, request: DiscoveryStepRequest, wait_timeout_s: float) -> tuple[bytes, FeatureUpdate | None]:
        """Run one discovery step; returns (reply payload, update or None).

        Raises:
            TransportError: fewer than ``expected_records`` records arrived in time, or on_step failed.
        """
        with self._step_lock:
            if self._cache is not None and self._cache[0] == request.episode:
                return self._cache[1], self._cache[2]
            if not self.wait_stored(request.expected_records, wait_timeout_s):
                if self._closing:
                    raise TransportError(f"discovery step {request.episode}: the service is closing")
                raise FeedbackTimeout(
                    f"discovery step {request.episode}: {self.stored} of {request.expected_records} "
                    f"records stored after {wait_timeout_s} s"
                )
            update: FeatureUpdate | None = None
            if self.on_step is not None:
                try:
                    new = self.store.records(offset=self.handed)
                    update = self.on_step(request.episode, new)
                    self.handed += len(new)
                except Exception as err:  # the service boundary: a failing algorithm must not kill it
                    log.exception("on_step failed for episode %d", request.episode)
                    raise TransportError(
                        f"discovery step {request.episode}: on_step failed: {type(err).__name__}: {err}"
                    ) from err
            if update is not None:
                payload = update.to_json()
                self.store.set_meta("feature_update", payload.decode("utf-8"))
                self.store.set_meta("feature_version", str(update.version))
                self.last_update = update
            else:
                payload = no_update_json(request.episode)
            self.steps += 1
            self._cache = (request.episode, payload, update)
            return payload, update

    def count_bad_step(self) -> None:
        """Count a refused step request."""
        with self._cond:
            self.bad_steps += 1

    def stats(self) -> dict[str, int]:
        """Counters: received, stored, duplicates, bad_records, steps, bad_steps."""
        with self._cond:
            return {
                "received": self.received,
                "stored": self.stored,
                "duplicates": self.duplicates,
                "bad_records": self.bad_records,
                "steps": self.steps,
                "bad_steps": self.bad_steps,
            }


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
        self.core = DiscoveryCore(store, on_step)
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
            # it, so it never stalls the session (ecosystem.md section 2.3).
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
        row = fast_record_row(payload, robot)
        if row is not None:
            return row
        try:
            record = record_from_json(payload)
        except TransportError as err:
            self.core.count_bad(str(err))
            return None
        if record.robot != robot:
            self.core.count_bad(f"record {record.record_id} of robot {record.robot!r} on {key}")
            return None
        return record_row(record)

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
        """Counters of the service (see :meth:`DiscoveryCore.stats`)."""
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


class DiscoveryClient:
    """Ask the discovery service of a run to run a step (the agents' side).

    Args:
        session: an open Zenoh session (not closed by this object).
        run: the run id.
    """

    def __init__(self, session: zenoh.Session, run: str) -> None:
        self.run = keys.validate_id(run, "run")
        self._session = session
        self._key = keys.discovery_step(run)
        try:
            self._querier = session.declare_querier(self._key)
        except zenoh.ZError as err:
            raise TransportError(f"cannot declare a querier on {self._key}: {err}") from err

    def wait_service(self, timeout_s: float = 5.0) -> bool:
        """Wait until a discovery service serves this run; returns whether one does."""
        return wait_until(lambda: bool(getattr(self._querier.matching_status, "matching", False)), timeout_s)

    def step(self, episode: int, expected_records: int, timeout_s: float = 60.0) -> FeatureUpdate | None:
        """Run discovery after ``episode`` once ``expected_records`` records are stored.

        Args:
            episode: the episode that just ended.
            expected_records: how many records the service must hold first (every record published so far).
            timeout_s: overall deadline (finding the service, waiting for records, running on_step).

        Returns:
            The FeatureUpdate, or None if no feature was accepted.

        Raises:
            FeedbackTimeout: no service, or no reply in time. TransportError: the service refused
                (e.g. records missing after its own deadline) or replied garbage.
        """
        request = DiscoveryStepRequest(episode=episode, expected_records=expected_records)
        deadline = time.monotonic() + timeout_s
        if not self.wait_service(min(timeout_s, 5.0)):
            raise FeedbackTimeout(f"no discovery service on {self._key} within {min(timeout_s, 5.0)} s")
        remaining = max(deadline - time.monotonic(), 0.001)
        try:
            replies = self._session.get(
                self._key, payload=request.to_json(), encoding=zenoh.Encoding.APPLICATION_JSON, timeout=remaining
            )
        except zenoh.ZError as err:
            raise TransportError(f"discovery step on {self._key} failed: {err}") from err
        for reply in replies:
            if reply.ok is not None:
                return decode_step_reply(reply.ok.payload.to_bytes())
            text = reply.err.payload.to_bytes().decode("utf-8", "replace") if reply.err is not None else ""
            if text == "Timeout":
                raise FeedbackTimeout(f"discovery step {episode}: no reply within {timeout_s} s")
            raise TransportError(text or f"discovery step {episode}: error reply without a reason")
        raise FeedbackTimeout(f"discovery step {episode}: no reply from {self._key}")

    def close(self) -> None:
        """Undeclare the querier (idempotent)."""
        try:
            self._querier.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclare failed: %s", err)

    def __enter__(self) -> DiscoveryClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FeatureSubscriber:
    """Keep the latest FeatureUpdate of a run (late joiners get the service's cached history).

    Args:
        session: an open Zenoh session (not closed by this object).
        run: the run id.
        on_update: optional callback for every newer update (runs on a Zenoh thread: keep it short).
        history: how many cached updates to fetch when joining.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        *,
        on_update: Callable[[FeatureUpdate], None] | None = None,
        history: int = 64,
    ) -> None:
        self.run = keys.validate_id(run, "run")
        self.bad = 0
        self._latest: FeatureUpdate | None = None
        self._on_update = on_update
        self._cond = threading.Condition()
        try:
            self._subscriber = ext.declare_advanced_subscriber(
                session,
                keys.discovery_features(run),
                self._on_sample,
                history=ext.HistoryConfig(detect_late_publishers=True, max_samples=history),
                recovery=ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True,
            )
        except zenoh.ZError as err:
            raise TransportError(f"cannot subscribe to {keys.discovery_features(run)}: {err}") from err

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            update = FeatureUpdate.from_json(sample.payload.to_bytes())
        except TransportError as err:
            with self._cond:
                self.bad += 1
            log.warning("bad feature update: %s", err)
            return
        with self._cond:
            if self._latest is not None and update.version <= self._latest.version:
                return
            self._latest = update
            self._cond.notify_all()
        if self._on_update is not None:
            self._on_update(update)

    @property
    def latest(self) -> FeatureUpdate | None:
        """The newest update seen (highest version), or None."""
        with self._cond:
            return self._latest

    @property
    def version(self) -> int:
        """The newest version seen, -1 if none."""
        latest = self.latest
        return -1 if latest is None else latest.version

    def wait_version(self, version: int, timeout_s: float = 5.0) -> FeatureUpdate | None:
        """Wait until an update with at least ``version`` arrived; returns it (or None on timeout)."""
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._latest is not None and self._latest.version >= version, timeout=timeout_s
            )
            return self._latest if ok else None

    def close(self) -> None:
        """Undeclare the subscriber (idempotent)."""
        try:
            self._subscriber.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclare failed: %s", err)

    def __enter__(self) -> FeatureSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(
    argv: Sequence[str] | None = None, *, on_step: OnStep | None = None, stop: threading.Event | None = None
) -> int:
    """``multicas discovery``: store a run's feedback records and serve discovery steps until stopped.

    Without ``on_step`` (the CLI wires the algorithm in) every step answers ``no_update``.

    Returns:
        0 on a clean stop, 2 for bad input (one-line error on stderr), 1 if Zenoh cannot open.
    """
    parser = service_parser("multicas discovery", main.__doc__)
    parser.add_argument("--store", required=True, type=Path, help="SQLite feedback store (created if missing)")
    parser.add_argument("--run", required=True, help="run id")
    parser.add_argument("--wait-timeout", type=float, default=10.0, help="seconds a step waits for its records")
    add_zenoh_arguments(parser)

    def serve(args: argparse.Namespace, event: threading.Event) -> None:
        keys.validate_id(args.run, "run")
        config = config_from_args(args)
        with (
            FeedbackStore(args.store) as store,
            open_session(config) as session,
            DiscoveryService(session, store, run=args.run, on_step=on_step, wait_timeout_s=args.wait_timeout),
        ):
            log.info("ready: discovery service for run %s, store %s", args.run, args.store)
            wait_stopped(event)

    return run_service(parser, argv, stop, serve)


__all__ = [
    "SCHEMA_VERSION",
    "DiscoveryClient",
    "DiscoveryCore",
    "DiscoveryService",
    "DiscoveryStepRequest",
    "FeatureSubscriber",
    "decode_step_reply",
    "main",
    "no_update_json",
]


if __name__ == "__main__":
    sys.exit(main())
