"""Tests of multicas.transport.records: RecordPublisher over real Zenoh peers on loopback (the ``pair`` and ``run``
fixtures of tests/multicas/conftest.py), against the discovery service and against a stand-in that never
acknowledges unless the test says so."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator

import pytest
import zenoh
from service_helpers import record

from multicas.campus import load_campus
from multicas.discovery.service import DiscoveryService
from multicas.errors import ConfigError, TransportError
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, keys
from multicas.transport.acks import RecordAck, parse_attachment
from multicas.transport.config import wait_until
from multicas.validation import RecordRules

pytestmark = pytest.mark.zenoh


class Service:
    """A stand-in for the discovery service: notes every (seq, acked) it receives, acknowledges on demand."""

    def __init__(self, session: zenoh.Session, run: str, robot: str = "robot_0") -> None:
        self.session, self.run, self.robot = session, run, robot
        self.seen: list[tuple[int, int]] = []
        self.streams: set[str] = set()
        self.subscriber = session.declare_subscriber(keys.feedback_records(run, robot), self._on_record)
        self.token: zenoh.LivelinessToken | None = None

    def _on_record(self, sample: zenoh.Sample) -> None:
        mark = parse_attachment(None if sample.attachment is None else sample.attachment.to_bytes())
        assert mark is not None
        self.streams.add(mark[0])
        self.seen.append(mark[1:])

    def ack(self, publisher: RecordPublisher, ack: RecordAck) -> None:
        """Put ``ack`` until the outbox shows it arrived (subscriptions take a moment to spread)."""

        def arrived() -> bool:
            self.session.put(keys.record_acks(self.run, self.robot), ack.to_json())
            return wait_until(lambda: publisher.unacked <= publisher.published - ack.acked - 1, 0.05)

        assert wait_until(arrived, 5.0)

    def up(self) -> None:
        self.token = self.session.liveliness().declare_token(keys.discovery_alive(self.run))

    def down(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def close(self) -> None:
        self.down()
        self.subscriber.undeclare()


@pytest.fixture
def service(pair, run) -> Iterator[Service]:
    stand_in = Service(pair[0], run)
    yield stand_in
    stand_in.close()


def test_settings_and_records_of_other_robots_are_refused(pair, run) -> None:
    _, client = pair
    for kwargs, message in [
        ({"resend_after_s": -1}, "resend_after_s must be > 0"),
        ({"resend_after_s": 0}, "resend_after_s must be > 0"),
        ({"match_timeout_s": "1"}, "match_timeout_s must be >= 0"),
        ({"max_unacked": 0}, "max_unacked must be >= 1"),
        ({"max_unacked": 2.0}, "max_unacked must be >= 1"),
    ]:
        with pytest.raises(ConfigError, match=message):
            RecordPublisher(client, run, "robot_0", **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        RecordPublisher(client, run, "robot/0")
    with RecordPublisher(client, run, "robot_0", match_timeout_s=0.1) as publisher:
        assert publisher.key == keys.feedback_records(run, "robot_0")
        with pytest.raises(TransportError, match="of robot 'robot_1' published on"):
            publisher.publish(record(0, robot="robot_1", run=run))
        with pytest.raises(TransportError, match="no subscriber"):
            publisher.publish(record(0, run=run))
        assert (publisher.published, publisher.unacked) == (0, 0)


def test_records_stored_by_the_discovery_service_are_acknowledged_and_forgotten(pair, run) -> None:
    server, client = pair
    records = [record(i, run=run) for i in range(40)]
    foreign = dataclasses.replace(record(41, run=run), features={**records[1].features, "color": "ultraviolet"})
    rules = RecordRules.for_campus(load_campus("small"))
    with (
        FeedbackStore(":memory:") as store,
        DiscoveryService(server, store, run=run, on_step=None, rules=rules),
        RecordPublisher(client, run, "robot_0") as publisher,
    ):
        assert publisher.publish_many([*records, foreign]) == 41
        assert publisher.flush(10.0), publisher.missing()
        assert publisher.unacked == 0
        assert publisher.missing() == ""
        assert publisher.published == 41
        assert publisher.resent == 0  # acknowledged in time: nothing sent twice
        assert store.count() == 40
        assert publisher.rejected == 1  # processed (so acknowledged) but refused, and the publisher is told why
        assert "ultraviolet" in publisher.reject_reason
        assert publisher.bad_acks == 0


def test_unacknowledged_records_stay_in_the_outbox_until_acknowledged(pair, run, service: Service) -> None:
    _, client = pair
    with RecordPublisher(client, run, "robot_0", resend_after_s=60.0) as publisher:
        records = [record(i, run=run) for i in range(3)]
        publisher.publish_many(records)
        assert publisher.unacked == 3
        assert publisher.missing() == f"robot_0: 3 records unacknowledged (seq 0-2, first {records[0].record_id})"
        assert wait_until(lambda: len(service.seen) == 3, 5.0)
        assert service.seen == [(0, -1), (1, -1), (2, -1)]
        assert service.streams == {publisher.stream}
        service.ack(publisher, RecordAck(publisher.stream, 1))
        assert publisher.unacked == 1
        assert publisher.missing() == f"robot_0: 1 records unacknowledged (seq 2-2, first {records[2].record_id})"
        publisher.publish(record(3, run=run))  # the next record tells what the publisher knows to be stored
        assert wait_until(lambda: len(service.seen) == 4, 5.0)
        assert service.seen[-1] == (3, 1)
        assert not publisher.flush(0.1)  # nothing is due for resending yet: flush gives up at its timeout
        assert publisher.resent == 0
        service.ack(publisher, RecordAck(publisher.stream, 3))
        assert publisher.flush(1.0)
        assert publisher.missing() == ""


def test_flush_resends_what_stays_unacknowledged(pair, run, service: Service) -> None:
    _, client = pair
    with RecordPublisher(client, run, "robot_0", resend_after_s=0.1) as publisher:
        publisher.publish_many(record(i, run=run) for i in range(3))
        service.ack(publisher, RecordAck(publisher.stream, 0))
        assert not publisher.flush(0.35)
        assert publisher.resent >= 2
        assert publisher.resent % 2 == 0  # every resend sends the whole outbox (seq 1 and 2)
        assert wait_until(lambda: len(service.seen) == 3 + publisher.resent, 5.0)
        assert set(service.seen[3:]) == {(1, 0), (2, 0)}  # resent with what is known to be stored
        service.ack(publisher, RecordAck(publisher.stream, 2))
        assert publisher.flush(1.0)
        assert publisher.unacked == 0


def test_flush_with_no_time_left_still_resends_what_is_overdue(pair, run, service: Service) -> None:
    _, client = pair
    with RecordPublisher(client, run, "robot_0", resend_after_s=0.05) as publisher:
        publisher.publish(record(0, run=run))
        assert not publisher.flush(0.0)  # nothing overdue yet: no resend, and no time to wait
        assert publisher.resent == 0
        time.sleep(0.06)
        assert not publisher.flush(0.0)  # overdue: resent once, then no time left for its ack
        assert publisher.resent == 1
        assert wait_until(lambda: len(service.seen) == 2, 5.0)


def test_publish_resends_too_when_the_outbox_waited_long_enough(pair, run, service: Service) -> None:
    _, client = pair
    with RecordPublisher(client, run, "robot_0", resend_after_s=0.05) as publisher:
        publisher.publish(record(0, run=run))
        assert publisher.resent == 0
        time.sleep(0.06)  # record 0 becomes overdue
        publisher.publish(record(1, run=run))  # sent, then the whole outbox is resent on the caller's thread
        assert publisher.resent == 2
        assert wait_until(lambda: len(service.seen) == 4, 5.0)
        assert service.seen == [(0, -1), (1, -1), (0, -1), (1, -1)]


def test_bad_foreign_and_stale_acks_change_nothing(pair, run, service: Service) -> None:
    _, client = pair
    with RecordPublisher(client, run, "robot_0", resend_after_s=60.0) as publisher:
        publisher.publish_many(record(i, run=run) for i in range(3))
        service.ack(publisher, RecordAck(publisher.stream, 1))
        acks = keys.record_acks(run, "robot_0")
        service.session.put(acks, b"not json")
        assert wait_until(lambda: publisher.bad_acks == 1, 5.0)
        service.session.put(acks, RecordAck(publisher.stream, 7).to_json())  # acknowledges records never sent
        assert wait_until(lambda: publisher.bad_acks == 2, 5.0)
        other = "000000000000" if publisher.stream != "000000000000" else "111111111111"
        service.session.put(acks, RecordAck(other, 2).to_json())  # another stream's: not ours, not bad
        service.session.put(acks, RecordAck(publisher.stream, 0).to_json())  # older than what we know
        service.session.put(acks, RecordAck(publisher.stream, 1, rejected=1, reason="no such door").to_json())
        assert wait_until(lambda: publisher.rejected == 1, 5.0)  # acks arrive in order: the others came first
        assert publisher.reject_reason == "no such door"
        assert publisher.bad_acks == 2
        assert publisher.unacked == 1


def test_a_full_outbox_waits_for_room_and_then_refuses(pair, run, service: Service) -> None:
    _, client = pair
    with RecordPublisher(client, run, "robot_0", max_unacked=2, match_timeout_s=0.2) as publisher:
        publisher.publish_many(record(i, run=run) for i in range(2))
        with pytest.raises(TransportError, match="2 records are still unacknowledged"):
            publisher.publish(record(2, run=run))
        assert publisher.published == 2
        service.ack(publisher, RecordAck(publisher.stream, 0))
        publisher.publish(record(2, run=run))  # room again
        assert publisher.unacked == 2
        assert publisher.published == 3


def test_a_discovery_service_that_comes_back_gets_the_outbox_at_once(pair, run, service: Service) -> None:
    _, client = pair
    service.up()
    with RecordPublisher(client, run, "robot_0", resend_after_s=0.05) as publisher:
        assert publisher.wait_matched()
        service.down()
        # Synchronising on the publisher's view of the token (there is no public one to wait for).
        assert wait_until(lambda: publisher._service_down, 5.0)
        publisher.publish_many(record(i, run=run) for i in range(2))
        assert not publisher.flush(0.2)
        assert publisher.resent == 0  # resending into the void is pointless, even when overdue
        service.up()
        assert wait_until(lambda: not publisher._service_down, 5.0)
        assert not publisher.flush(0.03)  # resends at once, not after resend_after_s
        assert publisher.resent == 2
        assert wait_until(lambda: len(service.seen) == 4, 5.0)
        assert service.seen[2:] == [(0, -1), (1, -1)]


def test_a_service_seen_up_from_the_start_triggers_no_resend(pair, run, service: Service) -> None:
    _, client = pair
    service.up()
    with RecordPublisher(client, run, "robot_0", resend_after_s=60.0) as publisher:
        publisher.publish_many(record(i, run=run) for i in range(2))
        assert not publisher.flush(0.2)
        assert publisher.resent == 0


def test_close_is_idempotent_and_a_closed_publisher_refuses_to_publish(pair, run, service: Service) -> None:
    _, client = pair
    publisher = RecordPublisher(client, run, "robot_0")
    publisher.publish(record(0, run=run))
    publisher.close()
    publisher.close()
    with pytest.raises(TransportError, match=r"publishing on .* failed"):
        publisher.publish(record(1, run=run))
