"""Discovery's messages: the versioned feature update it publishes, and the step request and its replies.

Step request: ``{"schema": 1, "type": "discovery_step", "episode": n, "expected_records": k}``.
Replies: a ``feature_update`` message, ``{"schema": 1, "type": "no_update", "episode": n}``, or an error
reply with a reason (bad request, fewer than k records within the deadline, the algorithm failed).
Every decoder here is total: any bytes decode or raise :class:`~multicas.errors.TransportError`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from multicas.errors import TransportError
from multicas.messages import decode_message, encode_message, message_counter, message_field, parse_json
from multicas.validation import MAX_COUNTER, MAX_FEATURES, clean_text, counter

#: The fields of :attr:`FeatureUpdate.result` and their types.
RESULT_FIELDS: dict[str, type] = {
    "obstacle": str,
    "features": str,
    "score": float,
    "gain": float,
    "accuracy_current": float,
    "accuracy_new": float,
    "p_value": float,
    "validation_rows": int,
    "explains": str,
    "removed": str,
}
STEP_KIND = "discovery_step"


def _result(raw: object, kind: str) -> dict[str, str | int | float]:
    """The ``result`` of a feature update, checked field by field (null is a float's NaN)."""
    if not isinstance(raw, dict) or not set(raw) <= set(RESULT_FIELDS):
        raise TransportError(f"{kind}: result must be an object with fields among {', '.join(RESULT_FIELDS)}")
    out: dict[str, str | int | float] = {}
    for name, value in raw.items():
        wanted = RESULT_FIELDS[name]
        if wanted is float and (value is None or (type(value) in (int, float))):
            out[name] = math.nan if value is None else float(value)
        elif wanted is int and type(value) is int:
            out[name] = counter(value, f"{kind}: result {name}")
        elif wanted is str and isinstance(value, str):
            out[name] = clean_text(value, f"{kind}: result {name}")
        else:
            raise TransportError(f"{kind}: result field {name!r} must be a {wanted.__name__}")
    return out


NO_UPDATE_KIND = "no_update"


@dataclass(frozen=True, slots=True, kw_only=True)
class FeatureUpdate:
    """A versioned set of active features, published by a discovery service.

    Attributes:
        version: increases by one with every accepted discriminator.
        active: kind ("door", "crosswalk", "global") -> active feature names.
        scope: "shared" or the robot id it applies to.
        episode: the episode after which the update was made.
        added: the features the last accepted discriminator added.
        result: what the accepted discriminator scored (:data:`RESULT_FIELDS`; a ``discoveries.csv``
            row without episode and robot), empty when unknown.
    """

    version: int
    active: Mapping[str, tuple[str, ...]]
    scope: str = "shared"
    episode: int = -1
    added: tuple[str, ...] = ()
    result: Mapping[str, str | int | float] = field(default_factory=dict)

    KIND = "feature_update"

    def to_json(self) -> bytes:
        """Encode as JSON bytes."""
        return encode_message(
            self.KIND,
            {
                "version": self.version,
                "active": {k: list(v) for k, v in self.active.items()},
                "scope": self.scope,
                "episode": self.episode,
                "added": list(self.added),
                "result": {
                    k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in self.result.items()
                },
            },
        )

    @classmethod
    def from_json(cls, payload: bytes | str) -> FeatureUpdate:
        """Decode and validate; raises TransportError with the reason."""
        kind = cls.KIND
        data = decode_message(payload, kind)
        active = message_field(data, kind, "active", dict)
        lists = active.values()
        if len(active) > MAX_FEATURES or not all(isinstance(v, list) and len(v) <= MAX_FEATURES for v in lists):
            raise TransportError(f"{kind}: active must map kinds to lists of names (at most {MAX_FEATURES})")
        names = {
            clean_text(k, f"{kind}: active kind"): tuple(clean_text(x, f"{kind}: active name") for x in v)
            for k, v in active.items()
        }
        added = message_field(data, kind, "added", list)
        if len(added) > MAX_FEATURES:
            raise TransportError(f"{kind}: added names more than {MAX_FEATURES} features")
        return cls(
            version=message_counter(data, kind, "version"),
            active=names,
            scope=message_field(data, kind, "scope", str),
            episode=counter(message_field(data, kind, "episode", int), f"{kind}: field 'episode'", low=-1),
            added=tuple(clean_text(x, f"{kind}: added name") for x in added),
            result=_result(data.get("result", {}), kind),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscoveryStepRequest:
    """Run discovery after ``episode`` once the store holds ``expected_records`` records."""

    episode: int
    expected_records: int

    def __post_init__(self) -> None:
        for name in ("episode", "expected_records"):
            value = getattr(self, name)
            if type(value) is not int or not 0 <= value <= MAX_COUNTER:
                raise TransportError(f"{STEP_KIND}: {name} must be an integer >= 0 and <= {MAX_COUNTER}, got {value!r}")

    def to_json(self) -> bytes:
        """Encode as JSON bytes."""
        return encode_message(STEP_KIND, {"episode": self.episode, "expected_records": self.expected_records})

    @classmethod
    def from_json(cls, payload: bytes | str) -> DiscoveryStepRequest:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, STEP_KIND)
        return cls(
            episode=message_field(data, STEP_KIND, "episode", int),
            expected_records=message_field(data, STEP_KIND, "expected_records", int),
        )


def no_update_json(episode: int) -> bytes:
    """The reply of a step that accepted no new feature."""
    return encode_message(NO_UPDATE_KIND, {"episode": episode})


def decode_step_reply(payload: bytes | str) -> FeatureUpdate | None:
    """A step reply: the FeatureUpdate, or None for ``no_update``; raises TransportError if malformed."""
    data = parse_json(payload, "discovery reply")
    if not isinstance(data, dict):
        raise TransportError("discovery reply: not a JSON object")
    if data.get("type") == NO_UPDATE_KIND:
        message_counter(decode_message(payload, NO_UPDATE_KIND), NO_UPDATE_KIND, "episode")
        return None
    return FeatureUpdate.from_json(payload)
