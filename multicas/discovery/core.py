"""The discovery service's transport-free core (any transport wraps it: Zenoh, or the in-memory stand-in)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, no_update_json
from multicas.errors import FeedbackTimeout, TransportError
from multicas.feedback import FeedbackRecord
from multicas.store import FeedbackStore

log = logging.getLogger(__name__)

#: The algorithm: ``on_step(episode, records)`` gets the records stored since its previous call (every
#: stored record on the first call, e.g. after a restart, so a restarted service recovers the whole log),
#: in arrival order, and returns a FeatureUpdate or None. Reading only the new rows keeps a step O(new).
OnStep = Callable[[int, list[FeedbackRecord]], FeatureUpdate | None]
_BAD_LOG_FIRST = 10
_BAD_LOG_EVERY = 1000


class ServiceCore:
    """The transport-free core of the discovery service: idempotent ingest, the step rule, the reply cache.

    Records are stored in a :class:`~multicas.store.FeedbackStore` (idempotent by record id). A step
    waits until the store holds the records the caller expects, hands ``on_step`` the records stored
    since its previous call, keeps the update it returns in the store's meta table, and caches the reply
    (a retried step request for the same episode gets the same answer). Used by the Zenoh service
    (:class:`multicas.discovery.service.DiscoveryService`) and by the in-memory transport.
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
        return self.ingest_rows([r.to_row() for r in records])

    def ingest_rows(self, records: Sequence[tuple[object, ...]], *, received: int | None = None) -> int:
        """Store record rows (as :meth:`FeedbackRecord.to_row` makes them); returns how many were new.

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
