"""Fleet-wide competence: one feedback profile lambda learned from every robot's records.

With ``--competence per-robot`` each robot learns lambda from the answers it received itself. With
``--competence shared`` the robots of a run share one :class:`FleetCompetence`: every feedback record the
run publishes goes into one log, and the profile of an obstacle action (with the run's operator model) is
fitted on all of them. Each robot still plans on its own model, keeps its own kappa (allowed levels) and
its own plan; only the estimate of lambda, and the answer counts its exploration and gates judge
confidence by, come from the fleet.

Robots may sense different features (per-robot discovery), so one profile is kept per (action, features):
with shared discovery every robot asks for the same one, which is fitted once per change of the data,
however many robots read it. A profile for a new feature set of an action starts from the hyperparameters
the action's previous profile chose by its search (:func:`multicas.profiles.carry_hyperparameters`), so a
feature update costs a refit, not a new search. The belief about lambda that robots build from the same
profiles on the same feature set is the same array for each of them: :meth:`FleetCompetence.belief`
computes it once and hands every such robot the same read-only arrays.

Where the robots are agent processes of their own (``multicas agent``), the fleet lives in the world, which
has every robot's records in the run's order: it fits each profile once and sends it to every agent
process as a :class:`FleetTable`, its predictions at every context a robot on those features can be in,
with the counts over the same rows (the wire format: :mod:`multicas.runtime.fleet_wire`). An agent process
holds a :class:`RelayedFleet` of the tables it received, whose profiles (:class:`TableProfile`) predict
exactly what the fitted ones do (the same floats: a run of processes writes the in-process metrics). So a
profile is fitted once per change of the data, not once per process, and no agent process reads another
robot's records.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from multicas.campus import Campus
from multicas.domain import DomainModel
from multicas.errors import ConfigError
from multicas.feedback import (
    CountsProfile,
    FeedbackLog,
    FeedbackProfile,
    FeedbackRecord,
    FeedbackTable,
    context_groups,
    mixed_radix,
)
from multicas.profiles import carry_hyperparameters

#: Beliefs kept by :meth:`FleetCompetence.belief` (robots on more feature sets recompute theirs).
BELIEF_CACHE_SIZE = 4

T = TypeVar("T")

#: How robots learn lambda (``--competence``): from their own records or from the fleet's.
COMPETENCE_MODES: tuple[str, ...] = ("per-robot", "shared")


@dataclass(eq=False)
class FittedProfile:
    """A fleet profile and the counts over the same rows and features.

    Attributes:
        profile: the fitted profile (GA2M or counts, under the run's operator model).
        counts: counts over the same rows and features (what credible bounds are built from).
        rows: the rows of the action's table it was fitted on.
        version: a number that changes with every fit (a robot refreshes its belief when it changed).
    """

    profile: FeedbackProfile
    counts: CountsProfile
    rows: int
    version: int


class FleetBeliefs:
    """What a robot reads of a fleet: its fitted profiles, and beliefs computed once for every robot that asks
    with the same domain, profiles and settings. Subclasses say where the profiles come from."""

    def __init__(self) -> None:
        self._versions: dict[int, int] = {}  # id of a profile (kept alive by the subclass) -> its last fit
        self._beliefs: OrderedDict[tuple[object, ...], tuple[tuple[object, ...], Any]] = OrderedDict()

    def fitted(self, action: str, features: tuple[str, ...]) -> FittedProfile | None:
        """The fleet's profile of ``action`` over ``features``; None while the fleet has no answer for it."""
        raise NotImplementedError

    def belief(
        self,
        domain: DomainModel,
        profiles: Mapping[str, FeedbackProfile],
        counts: Mapping[str, CountsProfile],
        settings: object,
        compute: Callable[[], T],
    ) -> T:
        """What ``compute`` returns for a robot on ``domain`` with these profiles, counts and settings;
        computed once for every robot that asks with the same campus, active features and objects.

        The entry holds the objects themselves (not only their ids), so an id is never reused while its
        entry lives; a profile refitted in place has a new fit number, so it is a new key.
        """
        parts = (domain.campus, *profiles.values(), *counts.values())
        key = (
            tuple(sorted((kind, tuple(names)) for kind, names in domain.active.items())),
            settings,
            id(domain.campus),
            tuple(sorted((a, id(p), self._versions.get(id(p), -1)) for a, p in profiles.items())),
            tuple(sorted((a, id(c)) for a, c in counts.items())),
        )
        cached = self._beliefs.get(key)
        if cached is not None:
            self._beliefs.move_to_end(key)
            value: T = cached[1]
            return value
        value = compute()
        self._beliefs[key] = (parts, value)
        while len(self._beliefs) > BELIEF_CACHE_SIZE:
            self._beliefs.popitem(last=False)
        return value


class FleetCompetence(FleetBeliefs):
    """lambda learned from every robot's records (see the module docstring).

    Args:
        campus: the run's campus.
        profile_factory: builds the unfitted profiles (one per action and feature set, kept for the run).
    """

    def __init__(self, campus: Campus, profile_factory: Callable[[], FeedbackProfile]) -> None:
        super().__init__()
        self.log = FeedbackLog(campus)
        self.profile_factory = profile_factory
        self._fitted: dict[tuple[str, tuple[str, ...]], FittedProfile] = {}
        self._latest: dict[str, FeedbackProfile] = {}
        self._fits = 0

    def add(self, record: FeedbackRecord) -> bool:
        """Take in one robot's record (idempotent by record id); returns False if it was known."""
        return self.log.add(record)

    @property
    def fits(self) -> int:
        """How many times a profile was fitted."""
        return self._fits

    def fitted(self, action: str, features: tuple[str, ...]) -> FittedProfile | None:
        """The profile of ``action`` over ``features``, fitted on every record so far (refitted only when
        records arrived since); None while the fleet has no answer for the action."""
        table = self.log.table(action)
        if len(table) == 0:
            return None
        key = (action, features)
        entry = self._fitted.get(key)
        if entry is not None and entry.rows == len(table):
            return entry
        if entry is None:
            profile = self.profile_factory()
            previous = self._latest.get(action)
            if previous is not None:
                carry_hyperparameters(previous, profile)
        else:
            profile = entry.profile
        profile.fit(table, features)
        self._fits += 1
        entry = FittedProfile(profile, CountsProfile().fit(table, features), len(table), self._fits)
        self._fitted[key] = entry
        self._latest[action] = profile
        self._versions[id(profile)] = self._fits
        return entry

    def table(self, action: str, features: tuple[str, ...], complete: DomainModel) -> FleetTable | None:
        """:meth:`fitted` as a :class:`FleetTable` over every context of ``action`` on ``features`` in the
        ``complete`` model (the campus with every feature active); None while the fleet has no answer."""
        entry = self.fitted(action, features)
        if entry is None:
            return None
        contexts = fleet_contexts(complete, action, features)
        every = np.ones(len(contexts), dtype=np.int64)
        yes = np.stack([entry.profile.predict_yes(contexts, every * level) for level in (1, 2)], axis=1)
        return FleetTable(action, features, entry.version, entry.rows, contexts, yes, entry.counts)


def fleet_contexts(complete: DomainModel, action: str, features: Sequence[str]) -> np.ndarray:
    """The distinct codes of ``features`` over the states of ``complete`` where ``action`` is the obstacle
    action: every context a robot sensing ``features`` can meet there (its states refine no further)."""
    return context_groups(complete, action, features).contexts.astype(np.int16)


@dataclass(frozen=True, eq=False)
class FleetTable:
    """A fitted fleet profile as what it predicts: all an agent process needs of it, with no model inside.

    Attributes:
        action: the obstacle action.
        features: the features the profile uses (its kind's, then the globals, as a robot asks for them).
        version: the fit number (:attr:`FittedProfile.version`).
        rows: the rows it was fitted on.
        contexts: int16 codes (n, len(features)), distinct rows: every context a robot on ``features`` meets.
        yes: float (n, 2): P(yes) in each context at levels 1 and 2.
        counts: the counts over the same rows and features.
    """

    action: str
    features: tuple[str, ...]
    version: int
    rows: int
    contexts: np.ndarray
    yes: np.ndarray
    counts: CountsProfile

    def fitted(self) -> FittedProfile:
        """The table as a fitted profile a robot plans with."""
        cardinality = self.counts.parts()[0]
        profile = TableProfile(self.features, cardinality, self.contexts, self.yes)
        return FittedProfile(profile, self.counts, self.rows, self.version)


class TableProfile:
    """A profile that predicts by looking up a :class:`FleetTable`'s contexts (it cannot be fitted here).

    Raises (from :meth:`predict_yes`):
        ConfigError: a context the table does not hold (the world sent another campus's or features' table).
    """

    def __init__(
        self, features: tuple[str, ...], cardinality: Sequence[int], contexts: np.ndarray, yes: np.ndarray
    ) -> None:
        self.features = tuple(features)
        self.cardinality = tuple(cardinality)
        keys = mixed_radix(contexts, self.cardinality)
        order = np.argsort(keys, kind="stable")
        self._keys, self._yes = keys[order], yes[order]

    def fit(self, table: FeedbackTable, features: Sequence[str]) -> TableProfile:
        """Refused: the fleet's profiles are fitted where its records are."""
        raise ConfigError("a relayed fleet profile is fitted by the world, not by an agent")

    def predict_yes(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """P(yes) for rows of codes over :attr:`features` at ``levels`` (1 or 2), as the fitted profile said."""
        keys = mixed_radix(np.asarray(codes), self.cardinality)
        if not len(self._keys):
            raise ConfigError(f"the fleet's profile over {'+'.join(self.features)} holds no context")
        pos = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        if not np.array_equal(self._keys[pos], keys):
            raise ConfigError(f"the fleet's profile over {'+'.join(self.features)} lacks a context of this robot")
        return self._yes[pos, np.asarray(levels, dtype=np.int64) - 1]


class RelayedFleet(FleetBeliefs):
    """The fleet of an agent process: the tables the world sent (:meth:`install`), as fitted profiles."""

    def __init__(self) -> None:
        super().__init__()
        self._entries: dict[tuple[str, tuple[str, ...]], FittedProfile] = {}

    def install(self, tables: Iterable[FleetTable]) -> int:
        """Take the world's tables (a table of a version already held is skipped); returns how many were new."""
        new = 0
        for table in tables:
            key = (table.action, table.features)
            held = self._entries.get(key)
            if held is not None and held.version == table.version:
                continue
            if held is not None:
                self._versions.pop(id(held.profile), None)
            entry = table.fitted()
            self._entries[key] = entry
            self._versions[id(entry.profile)] = entry.version
            new += 1
        return new

    def fitted(self, action: str, features: tuple[str, ...]) -> FittedProfile | None:
        """The table the world sent for ``action`` over ``features``; None if it sent none (no answer yet)."""
        return self._entries.get((action, features))
