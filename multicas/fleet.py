"""Fleet-wide competence: one feedback profile lambda learned from every robot's records.

With ``--competence per-robot`` each robot learns lambda from the answers it received itself. With
``--competence shared`` the robots of a run share one :class:`FleetCompetence`: every feedback record the
run publishes goes into one log, and the profile of an obstacle action (with the run's operator model) is
fitted on all of them. Each robot still plans on its own model, keeps its own kappa (allowed levels) and
its own plan; only the estimate of lambda, and the answer counts its exploration and gates judge
confidence by, come from the fleet.

Robots may sense different features (per-robot discovery), so one profile is kept per (action, features):
with shared discovery every robot asks for the same one, which is fitted once per change of the data,
however many robots read it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from multicas.campus import Campus
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord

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
        profile = self.profile_factory() if entry is None else entry.profile
        profile.fit(table, features)
        self._fits += 1
        entry = FittedProfile(profile, CountsProfile().fit(table, features), len(table), self._fits)
        self._fitted[key] = entry
        return entry
