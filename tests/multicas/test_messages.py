"""The wire messages: round trips, and one-line TransportErrors for every kind of bad payload."""

from __future__ import annotations

import json

import pytest

from multicas.errors import TransportError
from multicas.feedback import FeedbackRecord
from multicas.messages import (
    MAX_PAYLOAD_BYTES,
    RECORD_KIND,
    SCHEMA_VERSION,
    FeedbackAnswer,
    FeedbackQuery,
    decode_message,
    decode_record,
    decode_record_row,
    encode_message,
    encode_record,
    message_field,
)
from multicas.types import AnswerStatus

QUERY = FeedbackQuery(
    run="r",
    robot="robot_1",
    robot_index=1,
    episode=3,
    step=7,
    action="open",
    level=1,
    features={"region": "b1", "state": "closed"},
)
RECORD = FeedbackRecord(
    record_id="id-1",
    robot="robot_1",
    operator="op_a",
    episode=3,
    step=7,
    action="open",
    level=2,
    signal="override",
    features={"region": "b1"},
    run="r",
)


def test_query_answer_and_record_round_trip() -> None:
    assert FeedbackQuery.from_json(QUERY.to_json()) == QUERY
    answer = FeedbackAnswer(status=AnswerStatus.OK, signal="approve", operator="op_a")
    assert FeedbackAnswer.from_json(answer.to_json()) == answer
    assert decode_record(encode_record(RECORD)) == RECORD
    assert decode_record_row(encode_record(RECORD), "robot_1") == RECORD.to_row()


def test_an_answer_status_is_an_enum_member_and_reads_as_its_string() -> None:
    answer = FeedbackAnswer(status="busy")  # type: ignore[arg-type]  # what a decoder hands over
    assert answer.status is AnswerStatus.BUSY
    assert json.loads(answer.to_json())["status"] == "busy"
    with pytest.raises(TransportError, match="unknown status 'maybe'"):
        FeedbackAnswer(status="maybe")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"\xff\xfe", "not UTF-8"),
        (b"{not json", "not JSON"),
        (b"[1, 2]", "expected a JSON object"),
        (json.dumps({"schema": 99, "type": "feedback_query"}).encode(), "unsupported schema 99"),
        (json.dumps({"schema": SCHEMA_VERSION, "type": "other"}).encode(), "message type is 'other'"),
        (b" " * (MAX_PAYLOAD_BYTES + 1), "exceeds"),
    ],
)
def test_decode_message_names_what_is_wrong(payload: bytes, message: str) -> None:
    with pytest.raises(TransportError, match=message):
        decode_message(payload, "feedback_query")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"level": 3}, "level must be 0, 1 or 2"),
        ({"episode": "3"}, "field 'episode' has the wrong type str"),
        ({"step": True}, "field 'step' has the wrong type bool"),
        ({"features": {"region": 1}}, r"features\['region'\]: expected a string, got int"),
    ],
)
def test_a_bad_query_field_is_a_one_line_error(change: dict[str, object], message: str) -> None:
    body = {**json.loads(QUERY.to_json()), **change}
    with pytest.raises(TransportError, match=message):
        FeedbackQuery.from_json(json.dumps(body))


def test_a_missing_field_and_an_invalid_record_are_transport_errors() -> None:
    body = json.loads(encode_record(RECORD))
    del body["operator"]
    with pytest.raises(TransportError, match="missing field 'operator'"):
        decode_record(json.dumps(body))
    with pytest.raises(TransportError, match="level must be 1 or 2"):
        decode_record(encode_message(RECORD_KIND, {**RECORD.to_dict(), "level": 0}))


def test_the_fast_row_decoder_declines_what_it_does_not_vouch_for() -> None:
    payload = encode_record(RECORD)
    assert decode_record_row(payload, "robot_2") is None  # another robot's stream
    assert decode_record_row(payload, None) is None
    assert decode_record_row(b"\xff", "robot_1") is None
    odd = json.loads(payload)
    odd["features"] = {"region": 5}
    assert decode_record_row(json.dumps(odd).encode(), "robot_1") is None


def test_message_field_checks_types() -> None:
    assert message_field({"x": 1}, "k", "x", int) == 1
    with pytest.raises(TransportError, match="wrong type bool"):
        message_field({"x": True}, "k", "x", int)
    assert message_field({"x": True}, "k", "x", (bool, int)) is True
