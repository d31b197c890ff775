"""Fuzzing every decoder and file loader with hypothesis: only MulticasError subclasses may come out.

Three kinds of input: arbitrary bytes, arbitrary JSON documents, and valid messages with one field
replaced by an arbitrary JSON value (deep nesting, 2**63, lone surrogates, booleans, floats, ...). What a
decoder accepts must also be storable (SQLite takes the row) and, with the campus's rules, fit the campus.
"""

from __future__ import annotations

import contextlib
import json
import os
import tomllib
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from multicas.campus import Campus, load_campus, parse_campus
from multicas.discovery.messages import DiscoveryStepRequest, FeatureUpdate, decode_step_reply, no_update_json
from multicas.errors import MulticasError
from multicas.feedback import FeedbackRecord
from multicas.messages import (
    FeedbackAnswer,
    FeedbackQuery,
    checked_record,
    decode_message,
    decode_record,
    decode_record_row,
    encode_record,
    parse_json,
)
from multicas.runtime import RunConfig
from multicas.runtime.folder import stored_config
from multicas.runtime.resume import load_point
from multicas.store import FeedbackStore
from multicas.transport.acks import RecordAck, parse_attachment
from multicas.transport.status import decode_status, encode_status
from multicas.types import AnswerStatus
from multicas.validation import RecordRules
from operators.pool import parse_pool

#: Examples per test; ``MULTICAS_FUZZ_EXAMPLES=5000 python -m pytest tests/multicas/test_fuzz.py`` digs deeper.
EXAMPLES = int(os.environ.get("MULTICAS_FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SMALL = load_campus("small")
RULES = RecordRules.for_campus(SMALL)

_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.sampled_from([2**31, 2**63, -(2**63) - 1, 2**200]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(),
    st.sampled_from(["\ud800", "a\udfffb", "", " ", "open", "fly", "approve", "robot_0", "b1", "closed"]),
)
json_values = st.recursive(
    _scalars,
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


def _dumps(value: object) -> bytes:
    return json.dumps(value, ensure_ascii=True, allow_nan=True).encode("utf-8")


def _nested(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


def valid_record(i: int = 3) -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id("run", "robot_0", 0, i),
        robot="robot_0",
        operator="op_a",
        episode=0,
        step=i,
        action="open",
        level=1,
        signal="approve",
        features={"region": "b1", "size": "small", "color": "red", "mechanism": "push", "state": "closed"}
        | {"time_of_day": "morning"},
        run="run",
    )


VALID = {
    "record": json.loads(encode_record(valid_record())),
    "query": json.loads(
        FeedbackQuery(
            run="run",
            robot="robot_0",
            robot_index=0,
            episode=1,
            step=2,
            action="open",
            level=1,
            features=valid_record().features,
        ).to_json()
    ),
    "answer": json.loads(FeedbackAnswer(status=AnswerStatus.OK, signal="approve", operator="op_a").to_json()),
    "update": json.loads(FeatureUpdate(version=2, active={"door": ("region", "state")}, episode=3).to_json()),
    "step": json.loads(DiscoveryStepRequest(episode=3, expected_records=10).to_json()),
    "no_update": json.loads(no_update_json(4)),
    "ack": json.loads(RecordAck("0123456789ab", 5).to_json()),
    "status": json.loads(encode_status("discovery", "x", True, None, {"stored": 1}, {"writer": {"alive": True}})),
}


def _check_row(row: tuple[object, ...]) -> None:
    with FeedbackStore(":memory:") as store:
        new, refused = store.add_rows_checked([row])
    assert refused == []
    assert new == 1


def _decode_record_both_ways(payload: bytes) -> None:
    fast = decode_record_row(payload, "robot_0", RULES)
    try:
        full = decode_record(payload, RULES)
    except MulticasError:
        assert fast is None
        _checked_fails_too(payload)
        return
    _check_row(full.to_row())
    if fast is not None:
        assert fast == full.to_row()
    # The plain-record shortcut of decode_record decodes exactly as the field-by-field checks do.
    assert RULES.check(checked_record(decode_message(payload, "feedback_record"))) == full


def _checked_fails_too(payload: bytes) -> None:
    try:
        data = decode_message(payload, "feedback_record")
    except MulticasError:
        return
    with pytest.raises(MulticasError):
        RULES.check(checked_record(data))


DECODERS: dict[str, Callable[[bytes], object]] = {
    "json": lambda p: parse_json(p, "x"),
    "query": FeedbackQuery.from_json,
    "answer": FeedbackAnswer.from_json,
    "record": lambda p: decode_record(p),
    "record with rules": _decode_record_both_ways,
    "record row": lambda p: decode_record_row(p, "robot_0"),
    "update": FeatureUpdate.from_json,
    "step": DiscoveryStepRequest.from_json,
    "step reply": decode_step_reply,
    "ack": RecordAck.from_json,
    "status": decode_status,
    "attachment": parse_attachment,
}


def _only_ours(decode: Callable[[bytes], object], payload: bytes) -> None:
    with contextlib.suppress(MulticasError):
        decode(payload)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FUZZ
@given(payload=st.binary(max_size=300))
def test_decoders_take_any_bytes(name: str, payload: bytes) -> None:
    _only_ours(DECODERS[name], payload)


@pytest.mark.parametrize("name", sorted(DECODERS))
@FUZZ
@given(value=json_values)
def test_decoders_take_any_json(name: str, value: object) -> None:
    _only_ours(DECODERS[name], _dumps(value))


@pytest.mark.parametrize("kind", sorted(VALID))
@FUZZ
@given(data=st.data())
def test_decoders_take_valid_messages_with_one_field_broken(kind: str, data: st.DataObject) -> None:
    message = dict(VALID[kind])
    field = data.draw(st.sampled_from([*message, "extra"]))
    if data.draw(st.booleans()):
        message[field] = data.draw(json_values)
    else:
        message.pop(field, None)
    payload = _dumps(message)
    for decode in DECODERS.values():
        _only_ours(decode, payload)


@pytest.mark.parametrize("name", sorted(DECODERS))
def test_decoders_refuse_the_payloads_that_used_to_kill_the_service(name: str) -> None:
    base = dict(VALID["record"])
    hostile = [
        _nested(40_000),
        b'{"a": ' * 5000 + b"1" + b"}" * 5000,
        _dumps({**base, "episode": 2**63}),
        b'{"x": ' + b"9" * 5000 + b"}",
        _dumps({**base, "record_id": "\ud800"}),
        _dumps({**base, "action": "fly"}),
        _dumps({**base, "features": {**base["features"], "size": "\udfff"}}),
        _dumps({**VALID["step"], "expected_records": 10**9 * 10}),
    ]
    for payload in hostile:
        _only_ours(DECODERS[name], payload)
    with pytest.raises(MulticasError):
        decode_record(_dumps({**base, "action": "fly"}), RULES)
    assert decode_record_row(_dumps({**base, "episode": 2**63}), "robot_0") is None


# --- file loaders ---------------------------------------------------------------------------------
CAMPUS_DOC = tomllib.loads(resources.files("multicas").joinpath("data", "campuses", "small.toml").read_text("utf-8"))

toml_values = st.recursive(
    st.one_of(
        st.booleans(),
        st.integers(),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=12),
        st.sampled_from(["b1", "closed", "open", ".", "X", "a . b", "a b\nc d"]),
    ),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=3),
    max_leaves=12,
)


def _mutate(doc: Any, data: st.DataObject, top: bool = True) -> Any:
    """``doc`` with one value somewhere inside replaced (or removed); a TOML document stays a table."""
    if isinstance(doc, dict) and doc and (top or data.draw(st.integers(0, 3))):
        key = data.draw(st.sampled_from(sorted(doc)))
        out = dict(doc)
        if data.draw(st.integers(0, 4)) == 0:
            out.pop(key)
        else:
            out[key] = _mutate(doc[key], data, top=False)
        return out
    if isinstance(doc, list) and doc and data.draw(st.integers(0, 3)):
        i = data.draw(st.integers(0, len(doc) - 1))
        return [*doc[:i], _mutate(doc[i], data, top=False), *doc[i + 1 :]]
    return data.draw(toml_values)


@FUZZ
@given(data=st.data())
def test_the_campus_loader_takes_any_document(data: st.DataObject) -> None:
    doc = _mutate(CAMPUS_DOC, data)
    try:
        campus = parse_campus(doc, "fuzz.toml")
    except MulticasError:
        return
    assert isinstance(campus, Campus)
    assert len(campus.offices) >= 2


@FUZZ
@given(text=st.text(max_size=400))
def test_the_campus_loader_takes_any_text(text: str, tmp_path_factory: pytest.TempPathFactory) -> None:
    path = tmp_path_factory.mktemp("campus") / "c.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    with contextlib.suppress(MulticasError):
        load_campus(path)


POOL_DOC = {
    "pool": {"assignment": "fixed"},
    "operator": [
        {"id": "op_a", "noise": 0.1, "response_steps": 2, "robots": [0], "approve": {"door": [{"size": ["small"]}]}},
        {"id": "op_b", "approve": {"crosswalk": [{"traffic": "empty"}]}},
    ],
}


@FUZZ
@given(data=st.data())
def test_the_pool_loader_takes_any_document(data: st.DataObject) -> None:
    with contextlib.suppress(MulticasError):
        parse_pool(_mutate(POOL_DOC, data), SMALL, "fuzz.toml")


@FUZZ
@given(data=st.data())
def test_run_configs_take_any_values(data: st.DataObject) -> None:
    names = list(RunConfig.__dataclass_fields__)
    chosen = data.draw(st.lists(st.sampled_from(names), max_size=3, unique=True))
    with contextlib.suppress(MulticasError):
        RunConfig(**{name: data.draw(toml_values) for name in chosen})


@settings(max_examples=EXAMPLES // 2, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=400))
def test_stores_configs_and_resume_points_take_any_file(blob: bytes, tmp_path: Path) -> None:
    for name, load in (
        ("feedback.sqlite", lambda p: FeedbackStore(p).close()),
        ("config.json", lambda p: stored_config(p.parent)),
        ("resume.pkl", lambda p: load_point(p, {})),
    ):
        path = tmp_path / name
        path.write_bytes(blob)
        try:
            load(path)
        except MulticasError:
            pass
        finally:
            for extra in (path, path.with_name(name + "-wal"), path.with_name(name + "-shm")):
                extra.unlink(missing_ok=True)
