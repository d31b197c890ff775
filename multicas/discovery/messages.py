"""Discovery's messages: the versioned feature update it publishes, and the step request and its replies.

Step request: ``{"schema": 1, "type": "discovery_step", "episode": n, "expected_records": k}``.
Replies: a ``feature_update`` message, ``{"schema": 1, "type": "no_update", "episode": n}``, or an error
reply with a reason (bad request, fewer than k records within the deadline, the algorithm failed).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

from multicas.errors import TransportError
from multicas.messages import decode_message, encode_message, message_field

STEP_KIND = "discovery_step"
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
    """

    version: int
    active: Mapping[str, tuple[str, ...]]
    scope: str = "shared"
    episode: int = -1
    added: tuple[str, ...] = ()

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
            },
        )

    @classmethod
    def from_json(cls, payload: bytes | str) -> FeatureUpdate:
        """Decode and validate; raises TransportError with the reason."""
        data = decode_message(payload, cls.KIND)
        active = message_field(data, cls.KIND, "active", dict)
        if not all(isinstance(v, list) and all(isinstance(x, str) for x in v) for v in active.values()):
            raise TransportError(f"{cls.KIND}: active must map kinds to lists of names")
        return cls(
            version=message_field(data, cls.KIND, "version", int),
            active={k: tuple(v) for k, v in active.items()},
            scope=message_field(data, cls.KIND, "scope", str),
            episode=message_field(data, cls.KIND, "episode", int),
            added=tuple(message_field(data, cls.KIND, "added", list)),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscoveryStepRequest:
    """Run discovery after ``episode`` once the store holds ``expected_records`` records."""

    episode: int
    expected_records: int

    def __post_init__(self) -> None:
        if self.episode < 0 or self.expected_records < 0:
            raise TransportError(f"{STEP_KIND}: episode and expected_records must be >= 0")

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
    try:
        kind = json.loads(payload).get("type") if payload else None
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
        raise TransportError(f"discovery reply: not a JSON object ({err})") from err
    if kind == NO_UPDATE_KIND:
        decode_message(payload, NO_UPDATE_KIND)
        return None
    return FeatureUpdate.from_json(payload)
