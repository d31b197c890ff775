"""The fleet's profiles as the world sends them to agent processes (:class:`~multicas.fleet.FleetTable`).

With ``--competence shared`` the world fits each fleet profile once and sends it with the messages that
end an episode and start the next (``end``, ``reset``): per action and feature set, its predictions at
every context a robot on those features can meet, and the counts over the same rows. Arrays travel as
base64 of their little-endian bytes (a table of the large campus is a few kilobytes). The decoder is
total: any value gives tables whose arrays are in range for the campus, or a TransportError with a
one-line reason (the agent process counts the message as bad and goes on).
"""

from __future__ import annotations

import base64
import binascii
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from multicas.campus import GLOBAL, Campus
from multicas.domain import DomainModel, is_newer_update, kind_features, normalise_features
from multicas.errors import ConfigError, TransportError
from multicas.feedback import KIND_OF_ACTION, CountsProfile, FeedbackRecord
from multicas.fleet import FleetCompetence, FleetTable
from multicas.types import OBSTACLE_ACTION
from multicas.validation import MAX_COUNTER, MAX_FEATURES, clean_text

log = logging.getLogger(__name__)

#: The most tables one message may carry (two actions times every feature set the robots are on).
MAX_TABLES = 256
#: The most contexts (and counted contexts) one table may hold.
MAX_CONTEXTS = 1 << 20
_INT16, _INT64, _FLOAT = np.dtype("<i2"), np.dtype("<i8"), np.dtype("<f8")


def _pack(array: np.ndarray, dtype: np.dtype[Any]) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def encode_table(table: FleetTable) -> dict[str, Any]:
    """``table`` as JSON values."""
    cardinality, keys, stats = table.counts.parts()
    return {
        "action": table.action,
        "features": list(table.features),
        "version": table.version,
        "rows": table.rows,
        "contexts": _pack(table.contexts, _INT16),
        "n": len(table.contexts),
        "yes": _pack(table.yes, _FLOAT),
        "prior": float(table.counts.prior_strength),
        "keys": _pack(keys, _INT64),
        "k": len(keys),
        "stats": _pack(stats, _FLOAT),
        "cardinality": list(cardinality),
    }


def check_tables(value: object, where: str) -> tuple[dict[str, Any], ...]:
    """The tables of a world message as JSON objects, bounded (their contents are checked by
    :func:`decode_tables`, against the campus); TransportError naming ``where`` otherwise."""
    if not isinstance(value, list) or len(value) > MAX_TABLES:
        raise TransportError(f"{where}: must be a list of at most {MAX_TABLES} tables")
    if not all(isinstance(t, dict) for t in value):
        raise TransportError(f"{where}: every table must be an object")
    return tuple(value)


def _count(table: dict[str, Any], name: str, where: str, high: int = MAX_COUNTER) -> int:
    v = table.get(name)
    if type(v) is not int or not 0 <= v <= high:
        raise TransportError(f"{where}: {name} must be an integer in 0..{high}")
    return v


def _array(table: dict[str, Any], name: str, dtype: np.dtype[Any], shape: tuple[int, ...], where: str) -> np.ndarray:
    text = table.get(name)
    if not isinstance(text, str) or not text.isascii():
        raise TransportError(f"{where}: {name} must be base64 text")
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise TransportError(f"{where}: {name} is not base64") from None
    if len(raw) != dtype.itemsize * math.prod(shape):
        raise TransportError(f"{where}: {name} holds {len(raw)} bytes, expected {dtype.itemsize * math.prod(shape)}")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def _features(table: dict[str, Any], campus: Campus, kind: str, where: str) -> tuple[tuple[str, ...], list[int]]:
    names = table.get("features")
    if not isinstance(names, list) or len(names) > MAX_FEATURES:
        raise TransportError(f"{where}: features must be a list of feature names")
    features = tuple(clean_text(n, f"{where}: features") for n in names)
    if len(set(features)) != len(features):
        raise TransportError(f"{where}: a feature appears twice")
    unknown = [f for f in features if f not in campus.features[kind] and f not in campus.features[GLOBAL]]
    if unknown:
        raise TransportError(f"{where}: {unknown[0][:40]!r} is not a {kind} feature of the campus")
    cardinality = [len(campus.feature_values(kind, f)) for f in features]
    if table.get("cardinality") != cardinality:
        raise TransportError(f"{where}: cardinality must be {cardinality} (the campus's values of the features)")
    return features, cardinality


def decode_table(value: dict[str, Any], campus: Campus, where: str) -> FleetTable:
    """One table of :func:`encode_table`'s output, checked against ``campus``."""
    action = value.get("action")
    if not isinstance(action, str) or action not in KIND_OF_ACTION:
        raise TransportError(f"{where}: action must be one of {', '.join(KIND_OF_ACTION)}")
    where = f"{where} ({action})"
    features, cardinality = _features(value, campus, KIND_OF_ACTION[action], where)
    n, k = _count(value, "n", where, MAX_CONTEXTS), _count(value, "k", where, MAX_CONTEXTS)
    contexts = _array(value, "contexts", _INT16, (n, len(features)), where)
    if n and (contexts.min(initial=0) < 0 or np.any(contexts >= np.asarray(cardinality, dtype=np.int64))):
        raise TransportError(f"{where}: a context code out of range")
    if len(np.unique(contexts, axis=0)) != n:
        raise TransportError(f"{where}: a context appears twice")
    yes = _array(value, "yes", _FLOAT, (n, 2), where)
    if not np.all((yes >= 0.0) & (yes <= 1.0)):  # NaN fails too
        raise TransportError(f"{where}: yes must hold probabilities")
    keys = _array(value, "keys", _INT64, (k,), where)
    if k and (keys[0] < 0 or np.any(np.diff(keys) <= 0) or keys[-1] >= math.prod(c + 1 for c in cardinality)):
        raise TransportError(f"{where}: keys must be increasing context keys")
    stats = _array(value, "stats", _FLOAT, (k, 3, 2), where)
    if not np.all((stats >= 0.0) & (stats[..., 1] <= stats[..., 0])[..., None] & np.isfinite(stats)):
        raise TransportError(f"{where}: stats must be answer counts (n >= n_yes >= 0)")
    prior = value.get("prior")
    if type(prior) is not float or not 0.0 < prior < 1e6:
        raise TransportError(f"{where}: prior must be a positive number")
    counts = CountsProfile.from_parts(prior, features, cardinality, keys, stats)
    version, rows = _count(value, "version", where), _count(value, "rows", where)
    return FleetTable(action, features, version, rows, contexts, yes, counts)


def decode_tables(tables: Sequence[dict[str, Any]], campus: Campus, where: str) -> list[FleetTable]:
    """The tables of a world message (see :func:`check_tables`), each checked against ``campus``."""
    return [decode_table(t, campus, f"{where}[{i}]") for i, t in enumerate(tables)]


class FleetSender:
    """The world's side: the fleet fitted on every robot's records, and the tables each message carries.

    It follows each robot's active features as the world sends the updates (the agent process applies them
    by the same rule: a newer version, or none), so that the tables cover the feature sets the robots plan
    on: at the end of an episode every set in use, at the next start the sets the updates brought.

    Args:
        fleet: the fleet-wide competence (fed every robot's records by :meth:`add`, in the run's order).
        campus: the run's campus.
        complete: its complete model (whose contexts the tables cover).
        robots: the run's robots.
    """

    def __init__(self, fleet: FleetCompetence, campus: Campus, complete: DomainModel, robots: Sequence[str]) -> None:
        self.fleet, self.campus, self.complete = fleet, campus, complete
        initial = normalise_features(campus, campus.active)
        self.active: dict[str, tuple[dict[str, tuple[str, ...]], int]] = {r: (initial, 0) for r in robots}
        self._sent: set[tuple[str, tuple[str, ...]]] = set()
        self._encoded: dict[tuple[str, tuple[str, ...]], tuple[int, dict[str, Any]]] = {}

    def add(self, records: Sequence[FeedbackRecord]) -> None:
        """Every robot's new records, in the run's order."""
        for record in records:
            self.fleet.add(record)

    def follow(self, robot: str, active: Mapping[str, tuple[str, ...]], version: int | None) -> None:
        """A feature update sent to ``robot`` (ignored as the agent ignores it: an older version, bad names)."""
        held_version = self.active[robot][1]
        if not is_newer_update(version, held_version):
            return
        try:
            self.active[robot] = (normalise_features(self.campus, active), held_version if version is None else version)
        except ConfigError as err:
            log.warning("fleet: the update of %s is not one its agent can take: %s", robot, err)

    def _sets(self) -> list[tuple[str, tuple[str, ...]]]:
        """The (action, features) of every robot's profiles, in the order its agents refit them (robot by robot,
        action by action): a new feature set's profile carries the hyperparameters of the one fitted before."""
        keys = (
            (action, kind_features(active, kind))
            for active, _ in self.active.values()
            for kind, action in OBSTACLE_ACTION.items()
        )
        return list(dict.fromkeys(keys))

    def _encode(self, sets: Iterable[tuple[str, tuple[str, ...]]]) -> tuple[dict[str, Any], ...]:
        out = []
        for key in sets:
            entry = self.fleet.fitted(*key)
            if entry is None:
                continue
            cached = self._encoded.get(key)
            if cached is None or cached[0] != entry.version:  # tabulated once per fit
                table = self.fleet.table(*key, self.complete)
                assert table is not None  # the profile fitted just above
                cached = (entry.version, encode_table(table))
                self._encoded[key] = cached
            out.append(cached[1])
        return tuple(out)

    def at_end(self) -> tuple[dict[str, Any], ...]:
        """The tables of every feature set in use (fitted on every record so far)."""
        sets = self._sets()
        self._sent = set(sets)
        return self._encode(sets)

    def at_start(self) -> tuple[dict[str, Any], ...]:
        """The tables of the feature sets the updates since :meth:`at_end` brought."""
        new = [key for key in self._sets() if key not in self._sent]
        self._sent.update(new)
        return self._encode(new)
