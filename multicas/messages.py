"""Messages between robots, operators and the discovery service, and the authority interface.

Every message is JSON with a ``schema`` version field and is validated on receipt. The decoders are
total: any bytes either decode or raise :class:`~multicas.errors.TransportError` with a one-line reason
(too large, not UTF-8, not JSON, nested too deeply, integers out of range, strings that UTF-8 cannot
hold, wrong schema, missing or mistyped fields), which services send back (``reply_err``) or log and
count; they never crash on it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from multicas.errors import TransportError
from multicas.feedback import COMPACT_JSON, FeedbackRecord
from multicas.types import ACTIONS, AnswerStatus, Signal, shallow_fields
from multicas.validation import (
    MAX_COUNTER,
    MAX_FEATURES,
    MAX_TEXT,
    RecordRules,
    clean_text,
    counter,
    is_clean,
    is_plain_id,
    text_map,
    validate_id,
)

SCHEMA_VERSION = 1
_VALID_SIGNALS = frozenset(s.value for s in Signal)
MAX_PAYLOAD_BYTES = 64 * 1024
#: JSON nesting deeper than this is refused before parsing (no message of ours nests more than 3 levels).
MAX_DEPTH = 16


def _too_deep(text: str) -> bool:
    """Whether brackets nest deeper than :data:`MAX_DEPTH` (brackets inside strings count too: a cheap
    upper bound that only ever refuses payloads no multicas message produces)."""
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return False
    depth = 0
    for char in text:
        if char in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                return True
        elif char in "]}":
            depth -= 1
    return False


def parse_json(payload: bytes | str, kind: str) -> object:
    """Parse JSON of at most :data:`MAX_PAYLOAD_BYTES` and :data:`MAX_DEPTH` levels; TransportError otherwise."""
    if isinstance(payload, bytes | bytearray | memoryview):
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise TransportError(f"{kind}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
        try:
            payload = bytes(payload).decode("utf-8")
        except UnicodeDecodeError as err:
            raise TransportError(f"{kind}: payload is not UTF-8") from err
    elif not isinstance(payload, str):
        raise TransportError(f"{kind}: payload must be bytes or text, got {type(payload).__name__}")
    elif len(payload) > MAX_PAYLOAD_BYTES:
        raise TransportError(f"{kind}: payload of {len(payload)} characters exceeds {MAX_PAYLOAD_BYTES}")
    if _too_deep(payload):
        raise TransportError(f"{kind}: JSON nested deeper than {MAX_DEPTH} levels")
    try:
        return json.loads(payload)
    except json.JSONDecodeError as err:
        raise TransportError(f"{kind}: not JSON ({err.msg} at char {err.pos})") from err
    except (ValueError, RecursionError) as err:  # e.g. an integer of more than 4300 digits
        raise TransportError(f"{kind}: not usable JSON ({type(err).__name__})") from err


def decode_message(payload: bytes | str, kind: str) -> dict[str, Any]:
    """Parse a JSON message of type ``kind`` and check its size and schema; TransportError with the reason."""
    data = parse_json(payload, kind)
    if not isinstance(data, dict):
        raise TransportError(f"{kind}: expected a JSON object")
    if data.get("schema") != SCHEMA_VERSION:
        raise TransportError(f"{kind}: unsupported schema {data.get('schema')!r} (expected {SCHEMA_VERSION})")
    if data.get("type") != kind:
        raise TransportError(f"{kind}: message type is {data.get('type')!r}")
    return data


def message_field(data: Mapping[str, Any], kind: str, name: str, types: type | tuple[type, ...]) -> Any:
    """The field ``name`` of a decoded message, checked against ``types`` (bool is not an int here).

    Strings must be clean (:func:`multicas.validation.is_clean`) and integers within ``0 .. MAX_COUNTER``
    in absolute value (SQLite holds 64-bit integers only).
    """
    if name not in data:
        raise TransportError(f"{kind}: missing field {name!r}")
    value = data[name]
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise TransportError(f"{kind}: field {name!r} has the wrong type bool")
    if not isinstance(value, types):
        raise TransportError(f"{kind}: field {name!r} has the wrong type {type(value).__name__}")
    if isinstance(value, str) and not is_clean(value):
        raise TransportError(f"{kind}: field {name!r} is too long or not valid UTF-8 text")
    if type(value) is int and not -MAX_COUNTER <= value <= MAX_COUNTER:
        raise TransportError(f"{kind}: field {name!r} is outside -{MAX_COUNTER}..{MAX_COUNTER}")
    return value


def message_id(data: Mapping[str, Any], kind: str, name: str) -> str:
    """A string field that must be a single-chunk id (see :func:`multicas.transport.keys.validate_id`)."""
    value = message_field(data, kind, name, str)
    try:
        return validate_id(value, name)
    except ValueError as err:
        raise TransportError(f"{kind}: {err}") from None


def message_counter(data: Mapping[str, Any], kind: str, name: str) -> int:
    """An integer field in ``0 .. MAX_COUNTER``."""
    return counter(message_field(data, kind, name, int), f"{kind}: field {name!r}")


def _features(data: Mapping[str, Any], kind: str) -> dict[str, str]:
    return text_map(message_field(data, kind, "features", dict), f"{kind}: features")


def encode_message(kind: str, body: Mapping[str, Any]) -> bytes:
    """Encode ``body`` as a message of type ``kind`` with the schema version."""
    return COMPACT_JSON.encode({"schema": SCHEMA_VERSION, "type": kind, **body}).encode("utf-8")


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
        body = shallow_fields(self)
        body["features"] = dict(self.features)
        return encode_message(self.KIND, body)

    @classmethod
    def from_json(cls, payload: bytes | str) -> FeedbackQuery:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, cls.KIND)
        level = message_field(data, cls.KIND, "level", int)
        if level not in (0, 1, 2):
            raise TransportError(f"{cls.KIND}: level must be 0, 1 or 2, got {level}")
        action = message_field(data, cls.KIND, "action", str)
        if action not in ACTIONS:
            raise TransportError(f"{cls.KIND}: unknown action {action[:40]!r} (actions: {', '.join(ACTIONS)})")
        return cls(
            run=message_id(data, cls.KIND, "run"),
            robot=message_id(data, cls.KIND, "robot"),
            robot_index=message_counter(data, cls.KIND, "robot_index"),
            episode=message_counter(data, cls.KIND, "episode"),
            step=message_counter(data, cls.KIND, "step"),
            action=action,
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
        return encode_message(self.KIND, shallow_fields(self))

    @classmethod
    def from_json(cls, payload: bytes | str) -> FeedbackAnswer:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, cls.KIND)
        signal = data.get("signal")
        operator = data.get("operator")
        reason = data.get("reason", "")
        if signal is not None and (not isinstance(signal, str) or signal not in _VALID_SIGNALS):
            raise TransportError(f"{cls.KIND}: field 'signal' must be a signal ({', '.join(_VALID_SIGNALS)}) or null")
        if operator is not None:
            operator = message_id(data, cls.KIND, "operator")
        return cls(
            status=message_field(data, cls.KIND, "status", str),
            signal=signal,
            operator=operator,
            reason=clean_text(reason, f"{cls.KIND}: field 'reason'"),
        )


# -- the feedback record (the agents publish it, the discovery service stores it) -------------------

RECORD_KIND = "feedback_record"
_INT_FIELDS = ("episode", "step", "level")


def encode_record(record: FeedbackRecord) -> bytes:
    """A feedback record as JSON bytes: ``schema``, ``type``, then the record's fields in declaration order.

    From its shallow field dict (:meth:`FeedbackRecord.to_dict`), not ``dataclasses.asdict`` (which
    deep-copies): this is on the robots' hot path, about 5x faster.
    """
    return encode_message(RECORD_KIND, record.to_dict())


def decode_record(payload: bytes | str, rules: RecordRules | None = None) -> FeedbackRecord:
    """Decode and validate a feedback record (against ``rules`` too, if given); TransportError with the reason.

    Ids (record, robot, operator, run) are single key chunks of at most 128 characters, episode and
    step lie in ``0 .. MAX_COUNTER``; ``run`` may be empty. A plain record (:func:`_plain_record`, what
    multicas itself sends) is built straight from its parsed fields, any other by :func:`checked_record`,
    whose checks name what is wrong. Every agent process decodes every robot's records: this is hot.
    """
    data = decode_message(payload, RECORD_KIND)
    if _plain_record(data, None):
        record = FeedbackRecord(
            record_id=data["record_id"],
            robot=data["robot"],
            operator=data["operator"],
            episode=data["episode"],
            step=data["step"],
            action=data["action"],
            level=data["level"],
            signal=data["signal"],
            features=data["features"],
            run=data.get("run", ""),
        )
    else:
        record = checked_record(data)
    return record if rules is None else rules.check(record)


def checked_record(data: Mapping[str, Any]) -> FeedbackRecord:
    """The record of a parsed record message, field by field; TransportError naming the first bad field."""
    kind = RECORD_KIND
    run = data.get("run", "")
    if run != "":
        run = message_id(data, kind, "run")
    try:
        return FeedbackRecord(
            record_id=message_id(data, kind, "record_id"),
            robot=message_id(data, kind, "robot"),
            operator=message_id(data, kind, "operator"),
            episode=message_counter(data, kind, "episode"),
            step=message_counter(data, kind, "step"),
            action=message_field(data, kind, "action", str),
            level=message_field(data, kind, "level", int),
            signal=message_field(data, kind, "signal", str),
            features=_features(data, kind),
            run=run,
        )
    except ValueError as err:  # ConfigError from the record's own validation
        raise TransportError(f"{kind}: {err}") from err


def _plain_record(data: Mapping[str, Any], robot: str | None) -> bool:
    """Whether the parsed record ``data`` is plainly valid (and from ``robot``, if given): ids that
    :func:`~multicas.validation.is_plain_id` accepts, counters in range, level 1 or 2, a known signal, an
    ASCII action and ASCII features of at most 512 characters. Stricter than the field checks of
    :func:`decode_record`, never looser: a record it passes decodes there to the same fields."""
    names = ("record_id", "operator") if robot is not None else ("record_id", "operator", "robot")
    for name in names:
        if not is_plain_id(data.get(name)):
            return False
    action, features, run = data.get("action"), data.get("features"), data.get("run", "")
    if type(action) is not str or len(action) > MAX_TEXT or not action.isascii():
        return False
    for name in _INT_FIELDS:
        value = data.get(name)
        if type(value) is not int or not 0 <= value <= MAX_COUNTER:
            return False
    if (robot is not None and data.get("robot") != robot) or (run != "" and not is_plain_id(run)):
        return False
    signal = data.get("signal")
    if type(features) is not dict or data["level"] not in (1, 2) or type(signal) is not str:
        return False
    if signal not in _VALID_SIGNALS:
        return False
    if len(features) > MAX_FEATURES:
        return False
    for key, value in features.items():  # keys of a JSON object are always strings
        if type(value) is not str or not (key.isascii() and value.isascii()) or len(key) > 512 or len(value) > 512:
            return False
    return True


def decode_record_row(payload: bytes, robot: str | None, rules: RecordRules | None = None) -> tuple[object, ...] | None:
    """The store row (:meth:`FeedbackRecord.to_row`) of a plain, well-formed record payload from ``robot``.

    The fast path of the discovery service's writer: about twice as fast as
    ``decode_record(payload).to_row()`` because it builds no FeedbackRecord. It is stricter, never
    looser: whatever it accepts, :func:`decode_record` accepts with the same row (with the same
    ``rules``); on None the caller runs :func:`decode_record`, which also gives the reason.
    """
    if robot is None or len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        text = payload.decode("utf-8")
        if _too_deep(text):
            return None
        data = json.loads(text)
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    if type(data) is not dict or data.get("schema") != SCHEMA_VERSION or data.get("type") != RECORD_KIND:
        return None
    if not _plain_record(data, robot):
        return None
    features = data["features"]
    if rules is not None and rules.problem(data["action"], data["level"], data["signal"], features) is not None:
        return None
    return (
        data["record_id"],
        data.get("run", ""),
        robot,
        data["operator"],
        data["episode"],
        data["step"],
        data["action"],
        data["level"],
        data["signal"],
        COMPACT_JSON.encode(features),
    )


def request_all(authority: Authority, queries: Sequence[FeedbackQuery]) -> list[FeedbackAnswer]:
    """The answers to ``queries``, in order: one ``request_many`` when the authority has it (a pool over a
    transport then asks its operators at once), else one ``request`` after another; the same answers."""
    many = getattr(authority, "request_many", None)
    if many is not None and len(queries) > 1:
        return list(many(queries))
    return [authority.request(query) for query in queries]


@runtime_checkable
class Authority(Protocol):
    """Who answers feedback queries: a pool of operators, in process or over a transport."""

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        """Answer ``query`` (status ``ok``, ``busy``, ``timeout`` or ``error``). An authority may also have
        ``request_many(queries)``, equal to requesting each in order (:func:`request_all`)."""
        ...

    def reset(self) -> None:
        """Forget who is busy (a new episode starts)."""
        ...
