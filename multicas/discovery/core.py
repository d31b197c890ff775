"""The discovery service's transport-free core (any transport wraps it: Zenoh, or the in-memory stand-in)."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Sequence

from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, no_update_json
from multicas.errors import FeedbackTimeout, MulticasError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.store import FeedbackStore
from multicas.validation import RecordRules

log = logging.getLogger(__name__)

#: The algorithm: ``on_step(episode, records)`` gets the records stored since its previous call (every
#: stored record on the first call, e.g. after a restart, so a restarted service recovers the whole log),
#: in arrival order, and returns a FeatureUpdate or None. Reading only the new rows keeps a step O(new).
OnStep = Callable[[int, list[FeedbackRecord]], FeatureUpdate | None]
_BAD_LOG_FIRST = 10
_BAD_LOG_EVERY = 1000


class ServiceCore:
    """The transport-free core of the discovery service: idempotent ingest, the step rule, the reply cache.

    Records are stored in a :class:`~multicas.store.FeedbackStore` (idempotent by record id). A step is
    *ready* once the store holds the records the caller expects; it then hands ``on_step`` the records
    stored since its previous call, keeps the update it returns in the store's meta table, and caches
    the reply (a retried step request for the same episode gets the same answer). Stored rows are
    checked against ``rules`` once more before ``on_step`` sees them, so a store written by an older or
    foreign writer cannot make every step fail. Used by the Zenoh service
    (:class:`multicas.discovery.service.DiscoveryService`) and by the in-memory transport.

    Args:
        store: the feedback store (not closed here).
        on_step: the algorithm, or None (every step answers ``no_update``).
        rules: the campus's record rules, or None (records are checked for their shape only).
        skip_stored: hand ``on_step`` only records stored from now on (its state already holds the
            stored ones, e.g. a resumed run's engine); otherwise every stored record on the first step.
    """

    def __init__(
        self,
        store: FeedbackStore,
        on_step: OnStep | None,
        *,
        rules: RecordRules | None = None,
        skip_stored: bool = False,
    ) -> None:
        self.store = store
        self.on_step = on_step
        self.rules = rules
        self.stored = store.count()
        self.received = 0
        self.duplicates = 0
        self.bad_records = 0
        self.bad_stored = 0
        self.steps = 0
        self.bad_steps = 0
        self.step_failures = 0
        self._cond = threading.Condition()
        self._closing = False
        self._cache: tuple[int, bytes, FeatureUpdate | None] | None = None
        self._step_lock = threading.Lock()
        #: Rows of the store that on_step has been handed (by rowid order): each step passes only newer ones.
        self.handed = self.stored if skip_stored else 0
        saved = store.get_meta("feature_update")
        try:
            self.last_update: FeatureUpdate | None = FeatureUpdate.from_json(saved) if saved else None
        except TransportError as err:
            log.warning("%s: ignoring the stored feature update: %s", store.path, err)
            self.last_update = None

    def ingest(self, records: Sequence[FeedbackRecord]) -> int:
        """Store records (idempotent) and wake step waiters; returns how many were new."""
        return self.ingest_rows([r.to_row() for r in records])

    def ingest_rows(self, records: Sequence[tuple[object, ...]], *, received: int | None = None) -> int:
        """Store record rows (as :meth:`FeedbackRecord.to_row` makes them); returns how many were new.

        ``received``: how many payloads these rows came from (bad ones were counted already).
        """
        return self.ingest_checked(records, received=received)[0]

    def ingest_checked(
        self, records: Sequence[tuple[object, ...]], *, received: int | None = None
    ) -> tuple[int, list[tuple[int, str]]]:
        """Like :meth:`ingest_rows`; rows SQLite refuses are counted as bad and returned as (index, reason).

        Raises:
            MulticasError, sqlite3.Error: the store failed as a whole (nothing of the batch was stored).
        """
        new, refused = self.store.add_rows_checked(records) if records else (0, [])
        for _, reason in refused:
            self.count_bad(f"refused by the store: {reason}")
        with self._cond:
            self.received += len(records) if received is None else received
            self.duplicates += len(records) - len(refused) - new
            self.stored += new
            self._cond.notify_all()
        return new, refused

    def count_bad(self, reason: str) -> None:
        """Count (and, rate-limited, log) a record payload that could not be decoded or was refused."""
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
        """Whether a step is running right now."""
        return self._step_lock.locked()

    @property
    def closing(self) -> bool:
        """Whether :meth:`cancel` was called."""
        return self._closing

    def cancel(self) -> None:
        """Wake every waiting step: the service is closing."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()

    def ready(self, request: DiscoveryStepRequest) -> bool:
        """Whether ``request`` can be answered now (its records are stored, or its reply is cached)."""
        cache = self._cache
        return (cache is not None and cache[0] == request.episode) or self.stored >= request.expected_records

    def shortfall(self, request: DiscoveryStepRequest, waited_s: float) -> str:
        """Why ``request`` is not ready: how many of its records are stored after ``waited_s``."""
        return (
            f"discovery step {request.episode}: {self.stored} of {request.expected_records} "
            f"records stored after {waited_s:g} s"
        )

    def step(self, request: DiscoveryStepRequest, wait_timeout_s: float) -> tuple[bytes, FeatureUpdate | None]:
        """Wait (at most ``wait_timeout_s``) until ``request`` is ready, then run it (see :meth:`run_step`).

        Raises:
            TransportError: fewer than ``expected_records`` records arrived in time, or on_step failed.
        """
        if not self.ready(request) and not self.wait_stored(request.expected_records, wait_timeout_s):
            if self._closing:
                raise TransportError(f"discovery step {request.episode}: the service is closing")
            raise FeedbackTimeout(self.shortfall(request, wait_timeout_s))
        return self.run_step(request)

    def _new_records(self) -> list[FeedbackRecord]:
        rows = self.store.rows(offset=self.handed)
        records: list[FeedbackRecord] = []
        for row in rows:
            try:
                rid, run, robot, op, episode, step, action, level, signal, features = row
                record = FeedbackRecord(
                    record_id=rid,
                    run=run,
                    robot=robot,
                    operator=op,
                    episode=episode,
                    step=step,
                    action=action,
                    level=level,
                    signal=signal,
                    features=json.loads(features),
                )
                if self.rules is not None:
                    self.rules.check(record)
            except (MulticasError, ValueError, TypeError) as err:
                self.bad_stored += 1
                if self.bad_stored <= _BAD_LOG_FIRST:
                    log.warning("%s: skipping a stored record that does not fit: %s", self.store.path, err)
                continue
            records.append(record)
        self.handed += len(rows)
        return records

    def run_step(self, request: DiscoveryStepRequest) -> tuple[bytes, FeatureUpdate | None]:
        """Run one discovery step now; returns (reply payload, update or None).

        Raises:
            TransportError: on_step failed (the records it was handed are handed again next time).
        """
        with self._step_lock:
            if self._cache is not None and self._cache[0] == request.episode:
                return self._cache[1], self._cache[2]
            update: FeatureUpdate | None = None
            if self.on_step is not None:
                handed = self.handed
                try:
                    new = self._new_records()
                    update = self.on_step(request.episode, new)
                except Exception as err:  # the service boundary: a failing algorithm must not kill it
                    self.handed = handed
                    self.step_failures += 1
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
        """Counters: received, stored, duplicates, bad_records, bad_stored, steps, bad_steps, step_failures."""
        with self._cond:
            return {
                "received": self.received,
                "stored": self.stored,
                "duplicates": self.duplicates,
                "bad_records": self.bad_records,
                "bad_stored": self.bad_stored,
                "steps": self.steps,
                "bad_steps": self.bad_steps,
                "step_failures": self.step_failures,
            }
