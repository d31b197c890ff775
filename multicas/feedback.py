"""Feedback records, the columnar feedback table, and feedback profiles lambda.

A :class:`FeedbackRecord` is one signal a human gave: who asked (robot), who answered (operator), when,
for which action at which level, and the COMPLETE feature values the robot sensed at that moment (its
sensors give every feature; the profile uses only the active ones). The feedback profile lambda is
learned per obstacle action (``open`` at doors, ``cross`` at crosswalks).

Every profile here predicts a *binary* outcome, "yes" = approve at level 1 / no override at level 2,
at a given level. One model per action therefore covers both levels, and (in the GA2M, through a prior
both levels share) the level-1 answers, which come first while kappa is still {0, 1}, inform the level-2
estimate that decides whether level 3 may be unlocked; see :class:`CountsProfile` and :mod:`multicas.ga2m`
for the two model families.
"""

from __future__ import annotations

import json
import uuid
import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from multicas.campus import Campus
from multicas.domain import DomainModel
from multicas.errors import ConfigError, NotFittedError
from multicas.types import ACTION_INDEX, OBSTACLE_ACTION, Signal, shallow_fields

KIND_OF_ACTION: dict[str, str] = {action: kind for kind, action in OBSTACLE_ACTION.items()}

_SIGNAL_VALUES = frozenset(s.value for s in Signal)
#: The columns of a stored record (:meth:`FeedbackRecord.to_row`), in order.
#: ``json.dumps(..., separators=(",", ":"))`` without building an encoder per call: a stored record's features
#: (:meth:`FeedbackRecord.to_row`, :func:`multicas.messages.decode_record_row`) and every message of a run.
COMPACT_JSON = json.JSONEncoder(separators=(",", ":"))
RECORD_COLUMNS = ("record_id", "run", "robot", "operator", "episode", "step", "action", "level", "signal", "features")


@dataclass(frozen=True, slots=True, kw_only=True)
class FeedbackRecord:
    """One feedback signal. ``record_id`` makes storing it idempotent."""

    record_id: str
    robot: str
    operator: str
    episode: int
    step: int
    action: str
    level: int
    signal: str
    features: Mapping[str, str]
    run: str = ""

    def __post_init__(self) -> None:
        if self.level not in (1, 2):
            raise ConfigError(f"feedback record {self.record_id}: level must be 1 or 2, got {self.level!r}")
        if self.signal not in _SIGNAL_VALUES:
            raise ConfigError(f"feedback record {self.record_id}: unknown signal {self.signal!r}")

    @property
    def yes(self) -> bool:
        """Approve (level 1) or no override (level 2)."""
        return Signal(self.signal).is_yes

    def to_dict(self) -> dict[str, object]:
        """A JSON-ready dict."""
        out = shallow_fields(self)
        out["features"] = dict(self.features)
        return out

    def to_row(self) -> tuple[object, ...]:
        """The record as a row of :data:`RECORD_COLUMNS` (features as compact JSON): how it is stored."""
        return (
            self.record_id,
            self.run,
            self.robot,
            self.operator,
            self.episode,
            self.step,
            self.action,
            self.level,
            self.signal,
            COMPACT_JSON.encode(dict(self.features)),
        )

    @staticmethod
    def new_id(run: str, robot: str, episode: int, step: int) -> str:
        """A deterministic id for the signal a robot got at (episode, step) of a run."""
        return str(uuid.uuid5(uuid.NAMESPACE_URL, f"multicas:{run}:{robot}:{episode}:{step}"))


@dataclass(eq=False)
class FeedbackTable:
    """The feedback rows of one action as integer codes (campus value order; -1 = unknown value).

    Attributes:
        action: the obstacle action.
        columns: the complete feature names of the action's obstacle kind (kind features, then globals).
        cardinality: number of values per column.
        codes: int16 array (n_rows, n_columns).
        level: int8 array (n_rows,), 1 or 2.
        yes: bool array (n_rows,).
        robot / operator / episode: per-row provenance (for per-robot or per-operator views).
    """

    action: str
    columns: tuple[str, ...]
    cardinality: tuple[int, ...]
    codes: np.ndarray
    level: np.ndarray
    yes: np.ndarray
    robot: np.ndarray
    operator: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return len(self.yes)

    def column_indices(self, names: Sequence[str]) -> list[int]:
        """Positions of ``names`` in :attr:`columns`."""
        return [self.columns.index(n) for n in names]

    def subset(self, rows: np.ndarray) -> FeedbackTable:
        """The rows selected by an index or boolean array."""
        return FeedbackTable(
            self.action,
            self.columns,
            self.cardinality,
            self.codes[rows],
            self.level[rows],
            self.yes[rows],
            self.robot[rows],
            self.operator[rows],
            self.episode[rows],
        )


class _Columns:
    """One action's records as growing columns (capacity doubles), each record coded once as it arrives."""

    __slots__ = ("codes", "episode", "level", "n", "operator", "robot", "yes")

    def __init__(self, n_features: int) -> None:
        self.n = 0
        self.codes = np.empty((16, n_features), dtype=np.int16)
        self.level = np.empty(16, dtype=np.int8)
        self.yes = np.empty(16, dtype=bool)
        self.robot = np.empty(16, dtype=object)
        self.operator = np.empty(16, dtype=object)
        self.episode = np.empty(16, dtype=np.int64)

    def append(self, codes: list[int], record: FeedbackRecord) -> None:
        if self.n == self.level.size:
            for name in ("codes", "level", "yes", "robot", "operator", "episode"):
                old = getattr(self, name)
                grown = np.empty((2 * old.shape[0], *old.shape[1:]), dtype=old.dtype)
                grown[: self.n] = old[: self.n]
                setattr(self, name, grown)
        i = self.n
        self.codes[i] = codes
        self.level[i] = record.level
        self.yes[i] = record.yes
        self.robot[i] = record.robot
        self.operator[i] = record.operator
        self.episode[i] = record.episode
        self.n += 1


@dataclass(eq=False)
class FeedbackLog:
    """All feedback records a learner has seen, idempotent by record id, with cached columnar tables.

    Each record is coded into its action's columns once, as it arrives, so a table after new records is a
    copy of the columns (not a pass over every record in Python).
    """

    campus: Campus
    _records: dict[str, FeedbackRecord] = field(default_factory=dict)
    _columns: dict[str, _Columns] = field(default_factory=dict)
    _tables: dict[str, FeedbackTable] = field(default_factory=dict)
    _value_codes: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self._records)

    def add(self, record: FeedbackRecord) -> bool:
        """Add a record; returns False (and changes nothing) if its id was seen before."""
        if record.record_id in self._records:
            return False
        if record.action not in KIND_OF_ACTION:
            raise ConfigError(f"feedback record {record.record_id}: {record.action!r} is not an obstacle action")
        columns = self.columns(record.action)
        lookup = self._lookup(record.action)
        codes = [lookup[f].get(record.features.get(f, ""), -1) for f in columns]
        self._records[record.record_id] = record
        self._columns.setdefault(record.action, _Columns(len(columns))).append(codes, record)
        self._tables.pop(record.action, None)
        return True

    def extend(self, records: Iterable[FeedbackRecord]) -> int:
        """Add many records; returns how many were new."""
        return sum(self.add(r) for r in records)

    def records(self) -> list[FeedbackRecord]:
        """Every record, in arrival order."""
        return list(self._records.values())

    def columns(self, action: str) -> tuple[str, ...]:
        """The complete feature names for ``action``."""
        return self.campus.kind_features(KIND_OF_ACTION[action])

    def _lookup(self, action: str) -> dict[str, dict[str, int]]:
        """Feature -> value -> code, for ``action``'s features."""
        lookup = self._value_codes.get(action)
        if lookup is None:
            kind = KIND_OF_ACTION[action]
            values = {f: self.campus.feature_values(kind, f) for f in self.columns(action)}
            lookup = {f: {v: i for i, v in enumerate(vs)} for f, vs in values.items()}
            self._value_codes[action] = lookup
        return lookup

    def table(self, action: str) -> FeedbackTable:
        """The columnar table of ``action`` (rebuilt only when new records arrived)."""
        cached = self._tables.get(action)
        if cached is not None:
            return cached
        kind = KIND_OF_ACTION[action]
        columns = self.columns(action)
        cardinality = tuple(len(self.campus.feature_values(kind, f)) for f in columns)
        got = self._columns.get(action) or _Columns(len(columns))
        n = got.n
        table = FeedbackTable(
            action=action,
            columns=columns,
            cardinality=cardinality,
            codes=got.codes[:n].copy(),
            level=got.level[:n].copy(),
            yes=got.yes[:n].copy(),
            robot=got.robot[:n].copy(),
            operator=got.operator[:n].copy(),
            episode=got.episode[:n].copy(),
        )
        self._tables[action] = table
        return table


@runtime_checkable
class FeedbackProfile(Protocol):
    """lambda for one obstacle action: P(yes | active features, level)."""

    features: tuple[str, ...]

    def fit(self, table: FeedbackTable, features: Sequence[str]) -> FeedbackProfile:
        """Learn from ``table`` using only ``features``; returns self."""
        ...

    def predict_yes(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """P(yes) for rows of codes over :attr:`features` (shape (n, len(features))) at ``levels`` (n,)."""
        ...


def mixed_radix(codes: np.ndarray, cardinality: Sequence[int]) -> np.ndarray:
    """One integer per row for a tuple of codes (unknown values -1 map to their own digit)."""
    key = np.zeros(len(codes), dtype=np.int64)
    for j, card in enumerate(cardinality):
        key = key * (card + 1) + (codes[:, j].astype(np.int64) + 1)
    return key


@dataclass(eq=False)
class CountsProfile:
    """Posterior-mean (Beta) counts over the active-feature context, each level backed off to the other.

    ``P(yes | ctx, l) = (n_yes(ctx, l) + prior_strength * q) / (n(ctx, l) + prior_strength)`` with the prior
    mean ``q = (n_yes(ctx, l') + 1) / (n(ctx, l') + 2)`` taken from the *other* level ``l'``: answers at one
    level inform the other until the level has data of its own, and no answer is counted twice (so three
    refusals give 0.2, not near 0, and five approvals 0.86, not 0.96). With no data every probability is
    0.5 (the paper's uniform prior). The posterior of each level is ``Beta(prior_strength * q + n_yes,
    prior_strength * (1 - q) + n - n_yes)``, which :mod:`multicas.exploration` uses for credible bounds.
    """

    prior_strength: float = 2.0
    features: tuple[str, ...] = ()
    _cardinality: tuple[int, ...] = ()
    _keys: np.ndarray | None = None
    _stats: np.ndarray | None = None  # (n_keys, 3 [any, l1, l2], 2 [n, n_yes])

    def fit(self, table: FeedbackTable, features: Sequence[str]) -> CountsProfile:
        """Count the rows of ``table`` per active-feature context and level."""
        self.features = tuple(features)
        idx = table.column_indices(self.features)
        self._cardinality = tuple(table.cardinality[i] for i in idx)
        keys = mixed_radix(table.codes[:, idx], self._cardinality)
        uniq, inverse = np.unique(keys, return_inverse=True)
        stats = np.zeros((len(uniq), 3, 2))
        yes = table.yes.astype(float)
        for slot, rows in ((0, slice(None)), (1, table.level == 1), (2, table.level == 2)):
            stats[:, slot, 0] = np.bincount(inverse[rows], minlength=len(uniq))
            stats[:, slot, 1] = np.bincount(inverse[rows], weights=yes[rows], minlength=len(uniq))
        self._keys, self._stats = uniq, stats
        return self

    def parts(self) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
        """What the fitted counts are: the cardinality of :attr:`features`, the sorted context keys and their
        (any, l1, l2) x (n, n_yes) statistics (:meth:`from_parts` puts them together again)."""
        if self._keys is None or self._stats is None:
            raise NotFittedError("CountsProfile used before fit")
        return self._cardinality, self._keys, self._stats

    @classmethod
    def from_parts(
        cls,
        prior_strength: float,
        features: Sequence[str],
        cardinality: Sequence[int],
        keys: np.ndarray,
        stats: np.ndarray,
    ) -> CountsProfile:
        """Fitted counts from :meth:`parts` (checked by whoever received them)."""
        return cls(prior_strength, tuple(features), tuple(cardinality), keys, stats)

    def context_stats(self, codes: np.ndarray) -> np.ndarray:
        """The (any, l1, l2) x (n, n_yes) statistics of each row's context (zeros for unseen contexts)."""
        if self._keys is None or self._stats is None:
            raise NotFittedError("CountsProfile used before fit")
        keys = mixed_radix(np.asarray(codes), self._cardinality)
        if not len(self._keys):  # fitted on no rows: every context is unseen
            return np.zeros((len(keys), 3, 2))
        pos = np.clip(np.searchsorted(self._keys, keys), 0, len(self._keys) - 1)
        return np.where((self._keys[pos] == keys)[:, None, None], self._stats[pos], 0.0)

    def predict_yes(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """Posterior mean P(yes); unseen contexts get the prior 0.5."""
        stats = self.context_stats(codes)
        rows = np.arange(len(stats))
        lvl = np.asarray(levels, dtype=np.int64)
        other = 3 - lvl  # level 1 backs off to level 2 and vice versa
        q = (stats[rows, other, 1] + 1.0) / (stats[rows, other, 0] + 2.0)
        n, n_yes = stats[rows, lvl, 0], stats[rows, lvl, 1]
        return (n_yes + self.prior_strength * q) / (n + self.prior_strength)

    def level_counts(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """Number of answers seen for each row's context at its level (1 or 2)."""
        return self.level_answers(codes, levels)[0]

    def level_answers(self, codes: np.ndarray, levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Answers and yes answers seen for each row's context at its level (1 or 2)."""
        stats = self.context_stats(codes)
        rows, lvl = np.arange(len(stats)), np.asarray(levels, dtype=np.int64)
        return stats[rows, lvl, 0], stats[rows, lvl, 1]

    def context_counts(self, codes: np.ndarray) -> np.ndarray:
        """Number of rows (all levels) seen for each row's context."""
        return self.context_stats(codes)[:, 0, 0]


def state_codes(domain: DomainModel, features: Sequence[str], states: np.ndarray, kind: str) -> np.ndarray:
    """Codes of ``features`` (a subset of the domain's active features) in each of ``states``.

    Raises:
        ConfigError: a feature the domain does not sense for ``kind``.
    """
    names, codes = domain.feature_codes(kind)
    missing = [f for f in features if f not in names]
    if missing:
        raise ConfigError(f"state_codes: {missing[0]!r} is not an active {kind} feature (active: {', '.join(names)})")
    return codes[np.asarray(states, dtype=np.int64)][:, [names.index(f) for f in features]]


#: Per domain (weakly, as the planner's layouts): its :func:`context_groups`, by (action, features).
_GROUPS: weakref.WeakKeyDictionary[DomainModel, dict[tuple[str, tuple[str, ...]], ContextGroups]] = (
    weakref.WeakKeyDictionary()
)


@dataclass(frozen=True, slots=True, eq=False)
class ContextGroups:
    """The states of one obstacle action grouped by the values of some features (see :func:`context_groups`)."""

    states: np.ndarray  # the states whose obstacle action it is
    contexts: np.ndarray  # the distinct codes of the features among them, one row per context
    of_state: np.ndarray  # per state of ``states``: its row of ``contexts``


def context_groups(domain: DomainModel, action: str, features: Sequence[str]) -> ContextGroups:
    """The states of ``domain`` whose obstacle action is ``action``, grouped by the codes of ``features``.

    A profile over ``features`` answers alike in every state of a context, so whatever is computed from its
    answers is computed once per context and spread to the states (``values[of_state]``). Read-only arrays,
    computed once per domain, action and features.

    Raises:
        ConfigError: a feature the domain does not sense for the action's kind (as :func:`state_codes`).
    """
    table = _GROUPS.setdefault(domain, {})
    key = (action, tuple(features))
    cached = table.get(key)
    if cached is not None:
        return cached
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX[action])
    codes = state_codes(domain, key[1], states, KIND_OF_ACTION[action])
    if codes.shape[1] == 0:  # no feature: one context holds every state
        contexts, of_state = codes[: min(len(codes), 1)], np.zeros(len(codes), dtype=np.intp)
    else:
        contexts, of_state = np.unique(codes, axis=0, return_inverse=True)
    groups = ContextGroups(states, contexts, np.asarray(of_state, dtype=np.intp).reshape(-1))
    for array in (groups.states, groups.contexts, groups.of_state):
        array.flags.writeable = False
    table[key] = groups
    return groups


def feedback_array(domain: DomainModel, profiles: Mapping[str, FeedbackProfile]) -> np.ndarray:
    """lambda as the CAS needs it: P(approve | l1), P(no override | l2) for every state-action.

    Obstacle state-actions are predicted by the profile of their action (0.5 if none is fitted yet), once
    per context of the profile's features (:func:`context_groups`); every other state-action is 1 (nobody
    weighs in).
    """
    out = np.ones((domain.n_states, len(ACTION_INDEX), 2))
    for action in KIND_OF_ACTION:
        a = ACTION_INDEX[action]
        profile = profiles.get(action)
        groups = context_groups(domain, action, () if profile is None else profile.features)
        if groups.states.size == 0:
            continue
        if profile is None:
            out[groups.states, a, :] = 0.5
            continue
        n = len(groups.contexts)
        for slot, level in ((0, 1), (1, 2)):
            out[groups.states, a, slot] = profile.predict_yes(groups.contexts, np.full(n, level))[groups.of_state]
    return out
