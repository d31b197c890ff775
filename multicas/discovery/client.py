"""The agents' side of the discovery service over Zenoh: ask for a step, follow the feature updates."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh
from zenoh import ext

from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, decode_step_reply
from multicas.errors import FeedbackTimeout, TransportError
from multicas.transport import keys
from multicas.transport.config import is_matched, wait_until

log = logging.getLogger(__name__)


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
        return wait_until(lambda: is_matched(self._querier), timeout_s)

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
        return self.ask(episode, expected_records, timeout_s)()

    def ask(self, episode: int, expected_records: int, timeout_s: float = 60.0) -> Callable[[], FeatureUpdate | None]:
        """:meth:`step` in two halves: send the request now, and return what waits for its reply (so that
        the caller can do other work while the service runs the step). Raises as :meth:`step`."""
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
        return lambda: self._answer(replies, episode, timeout_s)

    def _answer(self, replies: zenoh.Handler[zenoh.Reply], episode: int, timeout_s: float) -> FeatureUpdate | None:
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
