"""The agent side of the feedback stream: publish a robot's FeedbackRecords until the store has them.

Records go on ``multicas/{run}/feedback/{robot}`` as JSON (:func:`multicas.messages.encode_record`)
through a publisher declared reliable with ``CongestionControl.BLOCK``: the default DROP loses
messages under bursts (measured: a third of a 200,000-message burst), BLOCK makes ``put`` wait instead.
Before the first ``put`` the publisher waits (with a deadline) until a subscriber matches.

Nothing is lost when the discovery service restarts, the router restarts or a message goes missing:
every record stays in the publisher's *outbox* until the store acknowledges it
(:mod:`multicas.transport.acks`: a stream id and sequence number in each record's attachment, the
service's ``record_ack`` after each committed batch). Unacknowledged records are resent when they stay
unacknowledged for ``resend_after_s``, and at once when the discovery service's liveliness token
reappears. :meth:`RecordPublisher.flush` waits until the outbox is empty (the step of a run does this
first) and otherwise says which records are missing. Resending happens on the caller's thread
(``publish`` and ``flush``); the Zenoh callbacks only note acknowledgements.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

import zenoh

from multicas.errors import ConfigError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import encode_record
from multicas.transport import keys
from multicas.transport.acks import RecordAck, format_attachment, new_stream_id
from multicas.transport.config import is_matched, wait_until

log = logging.getLogger(__name__)


@dataclass(slots=True)
class _Entry:
    """One unacknowledged record: its payload, when it was last sent and its id."""

    payload: bytes
    sent: float
    record_id: str


class RecordPublisher:
    """Publish one robot's feedback records until they are stored (see the module docstring).

    Args:
        session: an open Zenoh session (not closed by this object).
        run: the run id.
        robot: the robot id; every published record must carry it.
        match_timeout_s: how long the first publish waits for the discovery service's subscriber.
        resend_after_s: how long a record may stay unacknowledged before it is sent again.
        max_unacked: records the outbox may hold; ``publish`` waits (``match_timeout_s``) for room.

    Raises:
        ConfigError: invalid ids or settings. TransportError: Zenoh refused a declaration.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        robot: str,
        *,
        match_timeout_s: float = 5.0,
        resend_after_s: float = 2.0,
        max_unacked: int = 1_000_000,
    ) -> None:
        if not (isinstance(match_timeout_s, int | float) and match_timeout_s >= 0):
            raise ConfigError(f"RecordPublisher: match_timeout_s must be >= 0, got {match_timeout_s!r}")
        # 0 would make every record overdue at once: each publish and flush would resend the whole outbox.
        if not (isinstance(resend_after_s, int | float) and resend_after_s > 0):
            raise ConfigError(f"RecordPublisher: resend_after_s must be > 0, got {resend_after_s!r}")
        if not (isinstance(max_unacked, int) and max_unacked >= 1):
            raise ConfigError(f"RecordPublisher: max_unacked must be >= 1, got {max_unacked!r}")
        self.run = keys.validate_id(run, "run")
        self.robot = keys.validate_id(robot, "robot")
        self.key = keys.feedback_records(run, robot)
        self.match_timeout_s = float(match_timeout_s)
        self.resend_after_s = float(resend_after_s)
        self.max_unacked = max_unacked
        self.stream = new_stream_id(secrets.token_bytes(6))
        self.published = 0
        self.resent = 0
        self.rejected = 0
        self.reject_reason = ""
        self.bad_acks = 0
        self._matched = False
        self._seq = 0
        self._acked = -1
        self._outbox: OrderedDict[int, _Entry] = OrderedDict()
        self._cond = threading.Condition()
        self._resend_due = False
        self._service_went_away = False
        self._service_down = False  # its liveliness token went away and has not come back
        self._progress = time.monotonic()
        self._closed = False
        try:
            self._publisher = session.declare_publisher(
                self.key,
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._acks = session.declare_subscriber(keys.record_acks(run, robot), self._on_ack)
            self._alive = session.liveliness().declare_subscriber(
                keys.discovery_alive(run), self._on_alive, history=True
            )
        except zenoh.ZError as err:
            raise TransportError(f"cannot declare a publisher on {self.key}: {err}") from err

    # --- callbacks (Zenoh threads: note, never send) --------------------------------------------
    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = RecordAck.from_json(sample.payload.to_bytes())
        except TransportError as err:
            self.bad_acks += 1
            log.debug("bad acknowledgement on %s: %s", self.key, err)
            return
        if ack.stream != self.stream:
            return
        with self._cond:
            if ack.acked >= self._seq:  # acknowledges records this stream never sent
                self.bad_acks += 1
                return
            if ack.acked > self._acked:
                self._acked = ack.acked
                outbox = self._outbox
                while outbox and next(iter(outbox)) <= ack.acked:
                    outbox.popitem(last=False)
                self._progress = time.monotonic()
            if ack.rejected > self.rejected:
                self.rejected, self.reject_reason = ack.rejected, ack.reason
            self._cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with self._cond:  # back after going away: what it did not acknowledge may never have arrived
                self._resend_due = self._service_went_away and bool(self._outbox)
                self._service_down = False
                self._cond.notify_all()
            log.debug("discovery service of run %s is up", self.run)
        else:
            with self._cond:
                self._service_went_away = self._service_down = True
            log.info("the discovery service of run %s went away; records wait in %s's outbox", self.run, self.robot)

    # --- sending -------------------------------------------------------------------------------
    def wait_matched(self, timeout_s: float | None = None) -> bool:
        """Wait until a subscriber (the discovery service) matches; returns whether one does."""
        if not self._matched:
            timeout = self.match_timeout_s if timeout_s is None else timeout_s
            self._matched = wait_until(lambda: is_matched(self._publisher), timeout)
        return self._matched

    def _put(self, payload: bytes, seq: int, acked: int) -> None:
        try:
            self._publisher.put(payload, attachment=format_attachment(self.stream, seq, acked))
        except zenoh.ZError as err:
            raise TransportError(f"publishing on {self.key} failed: {err}") from err

    def _due(self, now: float) -> bool:
        """Whether the outbox should be resent now (call with the lock held)."""
        if not self._outbox:
            return False
        if self._resend_due:
            return True
        if self._service_down:  # resending into the void is pointless: wait for the token to come back
            return False
        first_sent = next(iter(self._outbox.values())).sent
        return now - max(self._progress, first_sent) >= self.resend_after_s

    def _resend(self) -> None:
        now = time.monotonic()
        with self._cond:
            entries = [(seq, entry.payload) for seq, entry in self._outbox.items()]
            for entry in self._outbox.values():
                entry.sent = now
            self._resend_due = False
            self._progress = now
            acked = self._acked
        for seq, payload in entries:
            self._put(payload, seq, acked)
        self.resent += len(entries)
        if entries:
            log.info("%s: resent %d unacknowledged records", self.robot, len(entries))

    def publish(self, record: FeedbackRecord) -> None:
        """Publish one record (blocks under congestion rather than dropping it; kept until acknowledged).

        Raises:
            TransportError: the record belongs to another robot, no subscriber appeared within
                ``match_timeout_s`` before the first record, the outbox stayed full, or the session is closed.
        """
        if record.robot != self.robot:
            raise TransportError(f"record {record.record_id} of robot {record.robot!r} published on {self.key}")
        if self._seq == 0 and not self.wait_matched():
            raise TransportError(f"no subscriber (discovery service) on {self.key} within {self.match_timeout_s} s")
        payload = encode_record(record)
        with self._cond:
            if len(self._outbox) >= self.max_unacked and not self._cond.wait_for(
                lambda: len(self._outbox) < self.max_unacked, timeout=self.match_timeout_s
            ):
                raise TransportError(f"{self.key}: {len(self._outbox)} records are still unacknowledged")
            seq = self._seq
            self._seq += 1
            now = time.monotonic()
            self._outbox[seq] = _Entry(payload, now, record.record_id)
            acked = self._acked
            due = self._due(now)
        self._put(payload, seq, acked)
        self.published += 1
        if due:
            self._resend()

    def publish_many(self, records: Iterable[FeedbackRecord]) -> int:
        """Publish several records in order; returns how many."""
        n = 0
        for record in records:
            self.publish(record)
            n += 1
        return n

    @property
    def unacked(self) -> int:
        """Records published but not yet acknowledged by the store."""
        with self._cond:
            return len(self._outbox)

    def missing(self) -> str:
        """A one-line description of the unacknowledged records (empty if there are none)."""
        with self._cond:
            if not self._outbox:
                return ""
            seqs = list(self._outbox)
            first_id = self._outbox[seqs[0]].record_id
        return f"{self.robot}: {len(seqs)} records unacknowledged (seq {seqs[0]}-{seqs[-1]}, first {first_id})"

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until the store acknowledged every record, resending as needed; returns whether it did.

        What is due is resent before the deadline is checked, so ``flush(0.0)`` still resends overdue
        records once (without waiting for their acknowledgement).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                now = time.monotonic()
                if not self._outbox:
                    return True
                due = self._due(now)
                if not due:
                    if now >= deadline:
                        return False
                    self._cond.wait(min(deadline - now, self.resend_after_s, 0.05))
                    continue
            self._resend()
            if time.monotonic() >= deadline:
                return self.unacked == 0

    def close(self) -> None:
        """Undeclare the publisher and its subscribers (idempotent; unacknowledged records are dropped)."""
        if self._closed:
            return
        self._closed = True
        for entity in (self._alive, self._acks, self._publisher):
            try:
                entity.undeclare()
            except zenoh.ZError as err:
                log.debug("undeclaring on %s failed: %s", self.key, err)

    def __enter__(self) -> RecordPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
