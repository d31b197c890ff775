"""The agent side of the feedback stream: publish a robot's FeedbackRecords to the discovery service.

Records go on ``multicas/{run}/feedback/{robot}`` as JSON (:func:`multicas.messages.encode_record`)
through a publisher declared reliable with ``CongestionControl.BLOCK``: the default DROP loses
messages under bursts (measured: a third of a 200,000-message burst), BLOCK makes ``put`` wait instead. Before the first
``put`` the publisher waits (with a deadline) until a subscriber matches, because records sent before
the discovery service's subscription is known are silently lost.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import zenoh

from multicas.errors import ConfigError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import encode_record
from multicas.transport import keys
from multicas.transport.config import is_matched, wait_until

log = logging.getLogger(__name__)


class RecordPublisher:
    """Publish one robot's feedback records reliably (see the module docstring).

    Args:
        session: an open Zenoh session (not closed by this object).
        run: the run id.
        robot: the robot id; every published record must carry it.
        match_timeout_s: how long the first publish waits for the discovery service's subscriber.

    Raises:
        ConfigError: invalid ids. TransportError: Zenoh refused the declaration.
    """

    def __init__(self, session: zenoh.Session, run: str, robot: str, *, match_timeout_s: float = 5.0) -> None:
        if not (isinstance(match_timeout_s, int | float) and match_timeout_s >= 0):
            raise ConfigError(f"RecordPublisher: match_timeout_s must be >= 0, got {match_timeout_s!r}")
        self.run = keys.validate_id(run, "run")
        self.robot = keys.validate_id(robot, "robot")
        self.key = keys.feedback_records(run, robot)
        self.match_timeout_s = float(match_timeout_s)
        self.published = 0
        self._matched = False
        try:
            self._publisher = session.declare_publisher(
                self.key,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        except zenoh.ZError as err:
            raise TransportError(f"cannot declare a publisher on {self.key}: {err}") from err

    def wait_matched(self, timeout_s: float | None = None) -> bool:
        """Wait until a subscriber (the discovery service) matches; returns whether one does."""
        if not self._matched:
            timeout = self.match_timeout_s if timeout_s is None else timeout_s
            self._matched = wait_until(lambda: is_matched(self._publisher), timeout)
        return self._matched

    def publish(self, record: FeedbackRecord) -> None:
        """Publish one record (blocks under congestion rather than dropping it).

        Raises:
            TransportError: the record belongs to another robot, no subscriber appeared within
                ``match_timeout_s`` before the first record, or the session is closed.
        """
        if record.robot != self.robot:
            raise TransportError(f"record {record.record_id} of robot {record.robot!r} published on {self.key}")
        if not self.wait_matched():
            raise TransportError(f"no subscriber (discovery service) on {self.key} within {self.match_timeout_s} s")
        try:
            self._publisher.put(encode_record(record))
        except zenoh.ZError as err:
            raise TransportError(f"publishing record {record.record_id} on {self.key} failed: {err}") from err
        self.published += 1

    def publish_many(self, records: Iterable[FeedbackRecord]) -> int:
        """Publish several records in order; returns how many."""
        n = 0
        for record in records:
            self.publish(record)
            n += 1
        return n

    def close(self) -> None:
        """Undeclare the publisher (idempotent)."""
        try:
            self._publisher.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclaring %s failed: %s", self.key, err)

    def __enter__(self) -> RecordPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
