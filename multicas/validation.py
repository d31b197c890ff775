"""Checks of what arrives from the network, before anything is stored or answered.

Two layers:

* shape checks every decoder applies (:func:`clean_text`, :func:`counter`): strings that SQLite and
  UTF-8 can hold (no lone surrogates, bounded length), integers in ``0 .. MAX_COUNTER`` (SQLite stores
  64-bit integers; the counters of a run never come near 2**31), booleans are not integers;
* :class:`RecordRules`, the campus's view of a feedback record: an obstacle action, every complete
  feature of its obstacle kind with one of the campus's values, a signal the level can have.

A record that fails is a :class:`~multicas.errors.TransportError` with a one-line reason; the services
count and log it and never store it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

from multicas.errors import ConfigError, TransportError
from multicas.types import OBSTACLE_ACTION, SIGNALS_AT_LEVEL

if TYPE_CHECKING:  # types only: this module imports nothing heavier than multicas.types
    from multicas.campus import Campus
    from multicas.feedback import FeedbackRecord

#: The largest episode, step, robot index, version or record count a message may carry.
MAX_COUNTER = 2**31 - 1
#: The longest id (run, robot, operator, record) anywhere; ids are single Zenoh key chunks.
MAX_ID_LENGTH = 128
_FORBIDDEN = frozenset("/*?#$")
#: The longest string a message may carry in a field (ids are shorter still: 128).
MAX_TEXT = 512
#: The most entries a features mapping may have.
MAX_FEATURES = 64
#: The signals each level can have, as strings.
LEVEL_SIGNALS: Mapping[int, frozenset[str]] = MappingProxyType(
    {level: frozenset(s.value for s in pair) for level, pair in SIGNALS_AT_LEVEL.items()}
)


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a valid single-chunk id, else raise ConfigError.

    Args:
        value: the candidate id.
        what: what the id names ("run", "robot", "operator"), for the message.

    Raises:
        ConfigError: the id is not a non-empty string or contains a forbidden character.
    """
    if is_plain_id(value):
        return value  # type: ignore[return-value]  # is_plain_id checked it is a str
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{what} id must be a non-empty string, got {value!r}")
    if len(value) > MAX_ID_LENGTH:
        raise ConfigError(f"{what} id {value[:20]!r}... is longer than {MAX_ID_LENGTH} characters")
    bad = sorted({c for c in value if c in _FORBIDDEN or c.isspace() or not c.isprintable()})
    if bad:
        raise ConfigError(f"{what} id {value!r} contains forbidden characters {''.join(bad)!r}")
    if value.startswith("@"):
        raise ConfigError(f"{what} id {value!r} must not start with '@' (reserved by Zenoh)")
    return value


def is_plain_id(value: object) -> bool:
    """A cheap test that implies :func:`validate_id` accepts ``value``: printable ASCII without spaces or
    the forbidden characters, 1 to :data:`MAX_ID_LENGTH` long, not starting with '@' (ids are checked on
    every message; the character-by-character scan of :func:`validate_id` is left for the others)."""
    return (
        type(value) is str
        and 0 < len(value) <= MAX_ID_LENGTH
        and value.isascii()
        and value.isprintable()
        and " " not in value
        and _FORBIDDEN.isdisjoint(value)
        and value[0] != "@"
    )


def is_clean(text: str, limit: int = MAX_TEXT) -> bool:
    """Whether ``text`` is at most ``limit`` characters and encodes as UTF-8 (no lone surrogates)."""
    if len(text) > limit:
        return False
    if text.isascii():
        return True
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def clean_text(value: object, where: str, limit: int = MAX_TEXT) -> str:
    """``value`` if it is a string :func:`is_clean` accepts; TransportError naming ``where`` otherwise."""
    if not isinstance(value, str):
        raise TransportError(f"{where}: expected a string, got {type(value).__name__}")
    if len(value) > limit:
        raise TransportError(f"{where}: longer than {limit} characters")
    if not is_clean(value, limit):
        raise TransportError(f"{where}: not valid UTF-8 text (lone surrogate)")
    return value


def counter(value: object, where: str, *, low: int = 0, high: int = MAX_COUNTER) -> int:
    """``value`` if it is an int (not a bool) in ``low .. high``; TransportError naming ``where`` otherwise."""
    if type(value) is not int:
        raise TransportError(f"{where}: expected an integer, got {type(value).__name__}")
    if not low <= value <= high:
        raise TransportError(f"{where}: {value} is outside {low}..{high}")
    return value


def text_map(value: object, where: str) -> dict[str, str]:
    """A features mapping: at most :data:`MAX_FEATURES` clean string keys and values."""
    if not isinstance(value, dict):
        raise TransportError(f"{where}: expected an object of strings")
    if len(value) > MAX_FEATURES:
        raise TransportError(f"{where}: more than {MAX_FEATURES} entries")
    for key, item in value.items():
        clean_text(key, f"{where} key")
        clean_text(item, f"{where}[{key[:40]!r}]")
    return value


@dataclass(frozen=True, slots=True)
class RecordRules:
    """What a feedback record of one campus may contain (see the module docstring).

    Attributes:
        source: the campus file, for messages.
        features: obstacle action -> complete feature -> its values.
        global_features: global feature -> its values (what a query about another action may name).
    """

    source: str
    features: Mapping[str, Mapping[str, frozenset[str]]]
    global_features: Mapping[str, frozenset[str]] = field(default_factory=dict)

    @classmethod
    def for_campus(cls, campus: Campus) -> RecordRules:
        """The rules of ``campus``: its obstacle actions and each one's complete features and values."""
        per_action = {
            action: MappingProxyType({f: frozenset(campus.feature_values(kind, f)) for f in campus.kind_features(kind)})
            for kind, action in OBSTACLE_ACTION.items()
        }
        globals_ = {f: frozenset(v) for f, v in campus.global_features.items()}
        return cls(source=campus.source, features=MappingProxyType(per_action), global_features=globals_)

    def query_problem(self, action: str, features: Mapping[str, object]) -> str | None:
        """Why a feedback query about ``action`` in a situation with ``features`` does not fit the campus.

        An obstacle action must carry its kind's complete features (as a record does); another action
        (a move, a wait) may carry global features only.
        """
        if action in self.features:
            return self.problem(action, 1, "approve", features)
        for name, value in features.items():
            values = self.global_features.get(name)
            if values is None:
                return f"{action!r} queries may name global features only, not {str(name)[:40]!r}"
            if value not in values:
                return f"feature {name!r} has a value {str(value)[:40]!r} that {self.source} does not know"
        return None

    def problem(self, action: str, level: int, signal: str, features: Mapping[str, object]) -> str | None:
        """Why a record with these fields does not fit the campus, or None if it does."""
        allowed = self.features.get(action)
        if allowed is None:
            return f"action {action[:40]!r} is not an obstacle action ({', '.join(self.features)})"
        if signal not in LEVEL_SIGNALS.get(level, ()):
            return f"signal {signal[:40]!r} is not possible at level {level}"
        if len(features) != len(allowed) or features.keys() != allowed.keys():
            missing = sorted(set(allowed) - set(features))
            extra = sorted(set(features) - set(allowed))
            what = f"missing {missing[0]!r}" if missing else f"unknown feature {str(extra[0])[:40]!r}"
            return f"features of {action!r} do not fit {self.source}: {what}"
        for name, values in allowed.items():
            if features[name] not in values:
                return f"feature {name!r} has a value {str(features[name])[:40]!r} that {self.source} does not know"
        return None

    def check(self, record: FeedbackRecord) -> FeedbackRecord:
        """``record`` if it fits the campus; TransportError with the reason otherwise."""
        reason = self.problem(record.action, record.level, record.signal, record.features)
        if reason is not None:
            raise TransportError(f"feedback record {record.record_id[:40]}: {reason}")
        return record
