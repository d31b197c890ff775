"""Tests of multicas.transport.acks: stream ids, record attachments, the record_ack message and the AckTracker."""

from __future__ import annotations

import json

import pytest

from multicas.errors import TransportError
from multicas.messages import encode_message
from multicas.transport.acks import (
    ACK_KIND,
    MAX_SEQ,
    AckTracker,
    RecordAck,
    format_attachment,
    is_stream_id,
    new_stream_id,
    parse_attachment,
)

S1, S2, S3 = "0123456789ab", "aaaaaaaaaaaa", "ffffffffffff"


def acked(tracker: AckTracker, stream: str) -> int:
    (_, ack) = tracker.acks([stream])[0]
    return ack.acked


# --- stream ids and attachments -------------------------------------------------------------------
def test_stream_ids_are_twelve_lower_case_hex_digits() -> None:
    assert new_stream_id(bytes(range(6))) == "000102030405"
    assert new_stream_id(b"\xff" * 8) == "ffffffffffff"  # longer tokens are cut
    assert new_stream_id(b"\x01") == "010000000000"  # shorter ones padded
    assert all(is_stream_id(new_stream_id(bytes([i] * 6))) for i in range(256))
    for bad in ("0123456789AB", "0123456789a", "0123456789abc", "0123456789ag", "", None, 12, b"0123456789ab"):
        assert not is_stream_id(bad), bad


@pytest.mark.parametrize(("seq", "acked_"), [(0, -1), (1, 0), (41, 17), (MAX_SEQ, MAX_SEQ - 1)])
def test_attachments_round_trip(seq: int, acked_: int) -> None:
    raw = format_attachment(S1, seq, acked_)
    assert raw == f"{S1}:{seq}:{acked_}".encode("ascii")
    assert parse_attachment(raw) == (S1, seq, acked_)


@pytest.mark.parametrize(
    "raw",
    [
        None,
        b"",
        b"0123456789ab",
        b"0123456789ab:1",
        b"0123456789ab:1:0:0",
        b"0123456789AB:1:0",  # upper case is not a stream id
        b"0123456789a:1:0",
        b"0123456789ab:x:0",
        b"0123456789ab:1:",
        b"0123456789ab:-1:-2",  # negative sequence number
        b"0123456789ab:3:3",  # acked must lie below seq
        b"0123456789ab:3:-2",
        b"0123456789ab:" + str(MAX_SEQ + 1).encode() + b":0",
        b"\xff\xfe\xfd:1:0",
        b"0123456789ab:1:0" + b" " * 60,  # longer than any attachment we write
        b"0123456789ab: 1:0",  # the forms int() tolerates but format_attachment never writes
        b"0123456789ab:+1:0",
        b"0123456789ab:1_0:0",
        b"0123456789ab:1:+0",
        b"0123456789ab:\xd9\xa1:0",
    ],
)
def test_malformed_attachments_are_none_never_an_exception(raw: bytes | None) -> None:
    assert parse_attachment(raw) is None


# --- RecordAck ------------------------------------------------------------------------------------
def test_record_ack_round_trips_and_has_the_documented_shape() -> None:
    ack = RecordAck(S1, 41, rejected=2, reason="level out of range")
    assert RecordAck.from_json(ack.to_json()) == ack
    assert RecordAck.from_json(ack.to_json().decode("utf-8")) == ack
    data = json.loads(ack.to_json())
    assert data["type"] == ACK_KIND
    assert {k: data[k] for k in ("stream", "acked", "rejected", "reason")} == {
        "stream": S1,
        "acked": 41,
        "rejected": 2,
        "reason": "level out of range",
    }
    assert RecordAck.from_json(RecordAck(S1, -1).to_json()) == RecordAck(S1, -1, 0, "")


def test_a_record_ack_without_reason_decodes_with_an_empty_one() -> None:
    payload = encode_message(ACK_KIND, {"stream": S1, "acked": 3, "rejected": 0})
    assert RecordAck.from_json(payload) == RecordAck(S1, 3)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"stream": "nope"}, "bad stream id"),
        ({"acked": -2}, "bad stream id, acked or rejected"),
        ({"rejected": -1}, "bad stream id, acked or rejected"),
        ({"acked": True}, "wrong type bool"),
        ({"acked": "3"}, "wrong type str"),
        ({"rejected": 1.5}, "wrong type float"),
        ({"stream": None}, "missing field 'stream'"),
    ],
)
def test_bad_record_acks_are_refused_with_the_reason(change: dict[str, object], message: str) -> None:
    body: dict[str, object] = {"stream": S1, "acked": 3, "rejected": 0, "reason": ""}
    body.update(change)
    body = {k: v for k, v in body.items() if v is not None}
    with pytest.raises(TransportError, match=message):
        RecordAck.from_json(encode_message(ACK_KIND, body))


def test_other_messages_and_garbage_are_not_acks() -> None:
    for payload in (b"", b"{", b"[1]", encode_message("feature_update", {"stream": S1, "acked": 1, "rejected": 0})):
        with pytest.raises(TransportError):
            RecordAck.from_json(payload)


# --- AckTracker -----------------------------------------------------------------------------------
def test_contiguous_records_advance_the_ack() -> None:
    tracker = AckTracker()
    assert tracker.acks([S1]) == []  # an unknown stream is not acknowledged
    for seq in range(5):
        tracker.processed("robot_0", S1, seq, seq - 1)
        assert tracker.acks([S1]) == [("robot_0", RecordAck(S1, seq))]
    assert tracker.gaps() == {}
    assert len(tracker) == 1


def test_out_of_order_records_are_acked_once_the_gap_closes() -> None:
    tracker = AckTracker()
    for seq in (0, 2, 3, 5):
        tracker.processed("robot_0", S1, seq, -1)
    assert acked(tracker, S1) == 0
    assert tracker.gaps() == {"robot_0": [(1, 4)]}  # per stream: from the first missing to the last
    tracker.processed("robot_0", S1, 1, -1)
    assert acked(tracker, S1) == 3
    assert tracker.gaps() == {"robot_0": [(4, 4)]}
    tracker.processed("robot_0", S1, 4, -1)
    assert acked(tracker, S1) == 5
    assert tracker.gaps() == {}


def test_duplicates_and_resent_old_records_change_nothing() -> None:
    tracker = AckTracker()
    for seq in (0, 1, 2, 1, 0, 2, 4, 4):
        tracker.processed("robot_0", S1, seq, -1)
    assert tracker.acks([S1]) == [("robot_0", RecordAck(S1, 2))]
    assert tracker.gaps() == {"robot_0": [(3, 3)]}


def test_a_new_stream_starts_where_its_publisher_says_it_stands() -> None:
    """A restarted service learns from the first record's ``acked`` field what an earlier incarnation stored."""
    tracker = AckTracker()
    tracker.processed("robot_0", S1, 120, 119)
    assert acked(tracker, S1) == 120
    tracker.processed("robot_0", S2, 50, 40)  # 41..49 are in flight or lost
    assert acked(tracker, S2) == 40
    assert tracker.gaps() == {"robot_0": [(41, 49)]}


def test_a_higher_acked_field_moves_the_stream_forward_and_drops_what_it_covers() -> None:
    tracker = AckTracker()
    for seq in (0, 3, 9):
        tracker.processed("robot_0", S1, seq, -1)
    tracker.processed("robot_0", S1, 10, 5)  # the publisher heard from an earlier incarnation that 0..5 are stored
    assert acked(tracker, S1) == 5
    assert tracker.gaps() == {"robot_0": [(6, 8)]}


def test_a_higher_acked_field_that_reaches_a_processed_record_acks_the_run_above_it() -> None:
    tracker = AckTracker()
    for seq in (0, 5, 6):
        tracker.processed("robot_0", S1, seq, -1)
    tracker.processed("robot_0", S1, 9, 4)  # 0..4 stored say the publisher; 5 and 6 are processed here
    assert acked(tracker, S1) == 6
    assert tracker.gaps() == {"robot_0": [(7, 8)]}


def test_the_acks_are_per_stream_and_name_their_robot() -> None:
    tracker = AckTracker()
    tracker.processed("robot_0", S1, 0, -1)
    tracker.processed("robot_1", S2, 0, -1)
    tracker.processed("robot_1", S2, 1, 0)
    assert tracker.acks([S2, S1, S2, S3]) == [("robot_1", RecordAck(S2, 1)), ("robot_0", RecordAck(S1, 0))]


def test_a_stream_id_reused_by_another_robot_starts_afresh() -> None:
    tracker = AckTracker()
    for seq in range(4):
        tracker.processed("robot_0", S1, seq, seq - 1)
    tracker.processed("robot_1", S1, 0, -1)
    assert tracker.acks([S1]) == [("robot_1", RecordAck(S1, 0))]
    assert len(tracker) == 1


def test_rejected_records_count_as_processed_and_carry_the_last_reason() -> None:
    tracker = AckTracker()
    tracker.processed("robot_0", S1, 0, -1)
    tracker.processed("robot_0", S1, 1, 0, "level 7 is not a level")
    tracker.processed("robot_0", S1, 2, 0, "x" * 500)
    (_, ack) = tracker.acks([S1])[0]
    assert (ack.acked, ack.rejected, ack.reason) == (2, 2, "x" * 200)  # the reason is cut to 200 characters
    assert RecordAck.from_json(ack.to_json()) == ack


def test_a_rejected_record_sent_again_is_counted_once() -> None:
    """A resend (the acknowledgement was late) must not make the publisher believe two records were refused."""
    tracker = AckTracker()
    tracker.processed("robot_0", S1, 0, -1, "bad")
    tracker.processed("robot_0", S1, 0, -1, "bad")
    tracker.processed("robot_0", S1, 2, -1, "worse")
    tracker.processed("robot_0", S1, 2, -1, "worse")
    (_, ack) = tracker.acks([S1])[0]
    assert (ack.acked, ack.rejected, ack.reason) == (0, 2, "worse")


def test_max_streams_forgets_the_least_recently_used_stream() -> None:
    tracker = AckTracker(max_streams=2)
    tracker.processed("robot_0", S1, 0, -1)
    tracker.processed("robot_1", S2, 0, -1)
    tracker.processed("robot_0", S1, 1, 0)  # S1 is used again: S2 is now the oldest
    tracker.processed("robot_2", S3, 0, -1)
    assert len(tracker) == 2
    assert [ack.stream for _, ack in tracker.acks([S1, S2, S3])] == [S1, S3]
    tracker.processed("robot_1", S2, 1, 0)  # a forgotten stream comes back where its publisher says it stands
    assert tracker.acks([S2]) == [("robot_1", RecordAck(S2, 1))]
    assert [ack.stream for _, ack in tracker.acks([S1, S2, S3])] == [S2, S3]


def test_a_stream_taken_over_by_another_robot_does_not_evict_a_third() -> None:
    tracker = AckTracker(max_streams=2)
    tracker.processed("robot_0", S1, 0, -1)
    tracker.processed("robot_1", S2, 0, -1)
    tracker.processed("robot_0", S1, 1, 0)
    tracker.processed("robot_2", S1, 0, -1)  # replaces S1's entry: the table does not grow
    assert len(tracker) == 2
    assert tracker.acks([S1, S2]) == [("robot_2", RecordAck(S1, 0)), ("robot_1", RecordAck(S2, 0))]


def test_max_ahead_resets_a_stream_with_too_many_records_above_a_gap() -> None:
    tracker = AckTracker(max_ahead=3)
    tracker.processed("robot_0", S1, 0, -1)
    for seq in (2, 3, 4):
        tracker.processed("robot_0", S1, seq, -1)
    assert tracker.gaps() == {"robot_0": [(1, 1)]}
    tracker.processed("robot_0", S1, 5, -1)  # a fourth above the gap: back to what the publisher knows
    assert acked(tracker, S1) == -1
    assert tracker.gaps() == {}
    tracker.processed("robot_0", S1, 0, -1)  # its resend from the start is acknowledged as usual
    assert acked(tracker, S1) == 0


def test_gaps_are_reported_per_robot_and_bounded() -> None:
    tracker = AckTracker()
    tracker.processed("robot_0", S1, 0, -1)
    tracker.processed("robot_0", S1, 5000, -1)
    tracker.processed("robot_1", S2, 3, -1)
    tracker.processed("robot_1", S2, 7, -1)
    gaps = tracker.gaps()
    assert gaps["robot_0"] == [(1, 1000)]  # at most 1000 missing numbers are looked at
    assert gaps["robot_1"] == [(0, 6)]  # a new stream starts at its acked -1: 0..2 and 4..6 are missing
    tracker.processed("robot_1", S2, 0, -1)
    tracker.processed("robot_1", S2, 1, -1)
    tracker.processed("robot_1", S2, 2, -1)
    assert tracker.gaps()["robot_1"] == [(4, 6)]
