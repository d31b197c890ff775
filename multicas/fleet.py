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
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from multicas.campus import Campus
from multicas.domain import DomainModel
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord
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


class FleetCompetence:
    """lambda learned from every robot's records (see the module docstring).

    Args:
        campus: the run's campus.
        profile_factory: builds the unfitted profiles (one per action and feature set, kept for the run).
    """

    def __init__(self, campus: Campus, profile_factory: Callable[[], FeedbackProfile]) -> None:
        self.log = FeedbackLog(campus)
        self.profile_factory = profile_factory
        self._fitted: dict[tuple[str, tuple[str, ...]], FittedProfile] = {}
        self._latest: dict[str, FeedbackProfile] = {}
        self._versions: dict[int, int] = {}  # id of a profile (kept alive in _fitted) -> its last fit
        self._fits = 0
        self._beliefs: OrderedDict[tuple[object, ...], tuple[tuple[object, ...], Any]] = OrderedDict()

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
