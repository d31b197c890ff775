"""Messages between robots, operators and the discovery service, and the authority interface.

Every message is JSON with a ``schema`` version field and is validated on receipt: a payload that is
not valid JSON, has the wrong schema version, misses a field or has a field of the wrong type raises
:class:`~multicas.errors.TransportError` with a one-line reason, which services send back (``reply_err``)
or log and count; they never crash on it.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, runtime_checkable

from multicas.errors import TransportError
from multicas.feedback import FeedbackRecord
from multicas.types import AnswerStatus, Signal

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024


def decode_message(payload: bytes | str, kind: str) -> dict[str, Any]:
    """Parse a JSON message of type ``kind`` and check its size and schema; TransportError with the reason."""
    if isinstance(payload, bytes | bytearray | memoryview):
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise TransportError(f"{kind}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as err:
            raise TransportError(f"{kind}: payload is not UTF-8") from err
    elif len(payload) > MAX_PAYLOAD_BYTES:
        raise TransportError(f"{kind}: payload of {len(payload)} characters exceeds {MAX_PAYLOAD_BYTES}")
    try:
        data = json.loads(payload)
    except json.JSONDecodeError as err:
        raise TransportError(f"{kind}: not JSON ({err.msg} at char {err.pos})") from err
    if not isinstance(data, dict):
        raise TransportError(f"{kind}: expected a JSON object")
    if data.get("schema") != SCHEMA_VERSION:
        raise TransportError(f"{kind}: unsupported schema {data.get('schema')!r} (expected {SCHEMA_VERSION})")
    if data.get("type") != kind:
        raise TransportError(f"{kind}: message type is {data.get('type')!r}")
    return data


def message_field(data: Mapping[str, Any], kind: str, name: str, types: type | tuple[type, ...]) -> Any:
    """The field ``name`` of a decoded message, checked against ``types`` (bool is not an int here)."""
    if name not in data:
        raise TransportError(f"{kind}: missing field {name!r}")
    value = data[name]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise TransportError(f"{kind}: field {name!r} has the wrong type bool")
    if not isinstance(value, types):
        raise TransportError(f"{kind}: field {name!r} has the wrong type {type(value).__name__}")
    return value


def _features(data: Mapping[str, Any], kind: str) -> dict[str, str]:
    features = message_field(data, kind, "features", dict)
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in features.items()):
        raise TransportError(f"{kind}: features must map strings to strings")
    return features


def encode_message(kind: str, body: Mapping[str, Any]) -> bytes:
    """Encode ``body`` as a message of type ``kind`` with the schema version."""
    return json.dumps({"schema": SCHEMA_VERSION, "type": kind, **body}, separators=(",", ":")).encode("utf-8")


@dataclass(frozen=True, slots=True, kw_only=True)
class FeedbackQuery:
    """What a robot asks a human: may I do ``action`` at ``level`` in this situation?"""

    run: str
    robot: str
    robot_index: int
    episode: int
    step: int
    action: str
    level: int
    features: Mapping[str, str] = field(default_factory=dict)

    KIND = "feedback_query"

    def to_json(self) -> bytes:
        """Encode as JSON bytes."""
        body = asdict(self)
        body["features"] = dict(self.features)
        return encode_message(self.KIND, body)

    @classmethod
    def from_json(cls, payload: bytes | str) -> FeedbackQuery:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, cls.KIND)
        level = message_field(data, cls.KIND, "level", int)
        if level not in (0, 1, 2):
            raise TransportError(f"{cls.KIND}: level must be 0, 1 or 2, got {level}")
        return cls(
            run=message_field(data, cls.KIND, "run", str),
            robot=message_field(data, cls.KIND, "robot", str),
            robot_index=message_field(data, cls.KIND, "robot_index", int),
            episode=message_field(data, cls.KIND, "episode", int),
            step=message_field(data, cls.KIND, "step", int),
            action=message_field(data, cls.KIND, "action", str),
            level=level,
            features=_features(data, cls.KIND),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class FeedbackAnswer:
    """An authority's answer: a signal (None at level 0) and who gave it, or why there is none."""

    status: AnswerStatus
    signal: str | None = None
    operator: str | None = None
    reason: str = ""

    KIND = "feedback_answer"

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "status", AnswerStatus(self.status))
        except ValueError:
            raise TransportError(f"{self.KIND}: unknown status {self.status!r}") from None

    def to_json(self) -> bytes:
        """Encode as JSON bytes."""
        return encode_message(self.KIND, asdict(self))

    @classmethod
    def from_json(cls, payload: bytes | str) -> FeedbackAnswer:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, cls.KIND)
        signal = data.get("signal")
        operator = data.get("operator")
        if signal is not None and not isinstance(signal, str):
            raise TransportError(f"{cls.KIND}: field 'signal' must be a string or null")
        if operator is not None and not isinstance(operator, str):
            raise TransportError(f"{cls.KIND}: field 'operator' must be a string or null")
        return cls(
            status=message_field(data, cls.KIND, "status", str),
            signal=signal,
            operator=operator,
            reason=str(data.get("reason", "")),
        )


# -- the feedback record (the agents publish it, the discovery service stores it) -------------------

RECORD_KIND = "feedback_record"
_RECORD_FIELDS = tuple(f.name for f in dataclasses.fields(FeedbackRecord))
_VALID_SIGNALS = frozenset(s.value for s in Signal)
_STR_FIELDS = ("record_id", "operator", "action", "signal")
_INT_FIELDS = ("episode", "step", "level")


def encode_record(record: FeedbackRecord) -> bytes:
    """A feedback record as JSON bytes: ``schema``, ``type``, then the record's fields in declaration order.

    Built field by field rather than with ``dataclasses.asdict`` (which deep-copies): this is on the
    robots' hot path, about 5x faster.
    """
    body: dict[str, object] = {"schema": SCHEMA_VERSION, "type": RECORD_KIND}
    for name in _RECORD_FIELDS:
        body[name] = getattr(record, name)
    body["features"] = dict(record.features)
    return json.dumps(body, separators=(",", ":")).encode("utf-8")


def decode_record(payload: bytes | str) -> FeedbackRecord:
    """Decode and validate a feedback record; raises TransportError with the reason."""
    kind = RECORD_KIND
    data = decode_message(payload, kind)
    try:
        return FeedbackRecord(
            record_id=message_field(data, kind, "record_id", str),
            robot=message_field(data, kind, "robot", str),
            operator=message_field(data, kind, "operator", str),
            episode=message_field(data, kind, "episode", int),
            step=message_field(data, kind, "step", int),
            action=message_field(data, kind, "action", str),
            level=message_field(data, kind, "level", int),
            signal=message_field(data, kind, "signal", str),
            features=_features(data, kind),
            run=str(data.get("run", "")),
        )
    except ValueError as err:  # ConfigError from the record's own validation
        raise TransportError(f"{kind}: {err}") from err


def decode_record_row(payload: bytes, robot: str | None) -> tuple[object, ...] | None:
    """The store row (:meth:`FeedbackRecord.to_row`) of a plain, well-formed record payload from ``robot``.

    The fast path of the discovery service's writer: about twice as fast as
    ``decode_record(payload).to_row()`` because it builds no FeedbackRecord. It is stricter, never
    looser: whatever it accepts, :func:`decode_record` accepts with the same row; on None the caller
    runs :func:`decode_record`, which also gives the reason.
    """
    if robot is None or len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        data = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return None
    if type(data) is not dict or data.get("schema") != SCHEMA_VERSION or data.get("type") != RECORD_KIND:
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


@runtime_checkable
class Authority(Protocol):
    """Who answers feedback queries: a pool of operators, in process or over a transport."""

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        """Answer ``query`` (status ``ok``, ``busy``, ``timeout`` or ``error``)."""
        ...

    def reset(self) -> None:
        """Forget who is busy (a new episode starts)."""
        ...
