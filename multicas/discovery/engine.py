"""Algorithm 1 run after every episode over a growing feedback log: the logic of a discovery service.

One :class:`DiscoveryEngine` serves one *scope*: ``"shared"`` (the fleet's pooled records, one service
for every robot) or a robot id (per-robot discovery on that robot's own records). It keeps the active
feature set it has accepted so far and answers every step with a versioned
:class:`~multicas.discovery.messages.FeatureUpdate` when a discriminator is accepted. The same engine runs
behind the Zenoh service, behind the in-memory transport and in the ``multicas discovery`` process.

With ``operator_model`` ``per-operator`` or ``mixture`` every pass works within a group of operators
(:mod:`multicas.discovery.groups`), so disagreement between operators adds no feature; with ``pooled``
(the paper's Algorithm 1), or while a single operator has answered, every record counts alike. Either way
an accepted feature names whose answers it explains (:attr:`~multicas.discovery.types.DiscoveryResult.explains`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from multicas.campus import Campus
from multicas.discovery.algorithm import apply, discover
from multicas.discovery.checks import redundant_features
from multicas.discovery.groups import grouped_discover
from multicas.discovery.messages import FeatureUpdate
from multicas.discovery.scoring import active_features
from multicas.discovery.types import DiscoveryResult, DiscoverySettings, ProfileFactory
from multicas.domain import build_domain, normalise_features
from multicas.errors import ConfigError
from multicas.feedback import KIND_OF_ACTION, FeedbackLog, FeedbackProfile, FeedbackRecord, FeedbackTable
from multicas.mixture import TypeChoice
from multicas.operator_models import OPERATOR_MODELS

log = logging.getLogger(__name__)


def result_summary(result: DiscoveryResult) -> dict[str, str | int | float]:
    """What an accepted discriminator scored, as ``discoveries.csv`` shows it (without episode and robot)."""
    return {
        "obstacle": str(result.kind),
        "features": "+".join(result.features),
        "score": round(float(result.score), 6),
        "gain": round(float(result.gain), 6),
        "accuracy_current": round(float(result.accuracy_current), 6),
        "accuracy_new": round(float(result.accuracy_new), 6),
        "p_value": round(float(result.p_value), 6),
        "validation_rows": int(result.validation_rows),
        "explains": ";".join(result.explains),
        "removed": "+".join(result.removed),
    }


#: A state of an action whose candidates were all rejected (in a pass over every record or within a group of
#: operators) is sampled again once the action has this share more answers: a pass on nearly the same data
#: would mostly repeat the same test (and repeating a significance test on the same evidence inflates its
#: false acceptances), at the cost of a GA2M fit per candidate.
REVISIT_GROWTH = 0.1

#: Algorithm 1's settings in a run: k = 3 candidates per pass, as in the journal version of the paper (with
#: k = 1 the single best-scored feature often cannot pass alpha alone when the human's rule needs two of
#: them, such as door mechanism AND size).
RUN_SETTINGS = DiscoverySettings(k=3)


class DiscoveryEngine:
    """Algorithm 1 over the records of one scope (see the module docstring).

    Args:
        campus: the campus (its complete feature space and initial active features).
        profile_factory: builds the unfitted profiles Algorithm 1 trains on candidates.
        rng: the engine's randomness (state sample and split of every pass).
        scope: ``"shared"`` or the robot id the engine serves.
        settings: Algorithm 1's parameters.
        operator_model: ``pooled``, ``per-operator`` or ``mixture`` (see the module docstring).
        screen: the cheap profile candidates are screened with before ``profile_factory`` trains D*
            (:func:`~multicas.discovery.algorithm.discover`), or None.
    """

    def __init__(
        self,
        campus: Campus,
        profile_factory: ProfileFactory,
        rng: np.random.Generator,
        scope: str = "shared",
        settings: DiscoverySettings = RUN_SETTINGS,
        operator_model: str = "pooled",
        screen: ProfileFactory | None = None,
    ) -> None:
        if operator_model not in OPERATOR_MODELS:
            raise ConfigError(f"unknown operator model {operator_model!r} (allowed: {', '.join(OPERATOR_MODELS)})")
        self.operator_model = operator_model
        self.screen = screen
        self._types = TypeChoice()
        self.campus = campus
        self.log = FeedbackLog(campus)
        self.profile_factory = profile_factory
        self.rng = rng
        self.scope = scope
        self.settings = settings
        self.active = normalise_features(campus, campus.active)
        self.domain = build_domain(campus, self.active)
        self.version = 0
        #: Every accepted pass: (episode, result), in order.
        self.accepted: list[tuple[int, DiscoveryResult]] = []
        #: The current profile per action (lambda-hat on every row, active features), refitted as data come.
        self.profiles: dict[str, FeedbackProfile] = {}
        #: Per action: its number of answers when a pass on one of its states last rejected every candidate.
        self._rejected_at: dict[str, int] = {}

    def on_step(self, episode: int, records: Sequence[FeedbackRecord]) -> FeatureUpdate | None:
        """Take in the records (idempotent), run one discovery pass, return an update if one was accepted."""
        # A canonical order (not arrival order), so that the seeded split is the same in memory and over Zenoh.
        self.log.extend(sorted(records, key=lambda r: (r.episode, r.step, len(r.robot), r.robot)))
        result = self._pass()
        if not result.accepted:
            log.debug("discovery (%s) episode %d: nothing added: %s", self.scope, episode, result.reason)
            return None
        self.active = normalise_features(self.campus, apply(self.active, result, self.campus))
        self.domain = build_domain(self.campus, self.active)
        self.version += 1
        self.accepted.append((episode, result))
        dropped = f", dropped {result.removed}" if result.removed else ""
        log.info(
            "discovery (%s) episode %d: added %s (gain %.3f)%s",
            self.scope,
            episode,
            result.features,
            result.gain,
            dropped,
        )
        return FeatureUpdate(
            version=self.version,
            active=self.active,
            scope=self.scope,
            episode=episode,
            added=tuple(result.features),
            result=result_summary(result),
        )

    def _pruned(self, result: DiscoveryResult, tables: Mapping[str, FeedbackTable]) -> DiscoveryResult:
        """``result`` with the earlier discoveries of its kind that it makes redundant (``settings.prune``)."""
        kind, action = result.kind, result.action
        if not self.settings.prune or kind is None or action is None:
            return result
        earlier = [
            name
            for _, done in self.accepted
            if done.kind == kind
            for name, key in zip(done.features, done.feature_kinds, strict=True)
            if key == kind and name not in result.features and name not in self.campus.global_features
        ]
        if not earlier:
            return result
        after = apply(self.active, result, self.campus)[kind]
        removed = redundant_features(tables[action], after, list(dict.fromkeys(earlier)))
        if removed:
            log.info("discovery (%s): %s makes %s redundant", self.scope, "+".join(result.features), "+".join(removed))
        return replace(result, removed=removed)

    def _pass(self) -> DiscoveryResult:
        """One pass of Algorithm 1 over the log (within groups of operators unless pooled)."""
        tables = {action: self.log.table(action) for action in KIND_OF_ACTION}
        answered = {str(o) for table in tables.values() for o in table.operator}
        fresh = [
            action
            for action, table in tables.items()
            if len(table) >= self._rejected_at.get(action, 0) * (1.0 + REVISIT_GROWTH)
        ]
        grouped = self.operator_model != "pooled" and len(answered) > 1
        if grouped:
            result = grouped_discover(
                tables,
                self.domain,
                self.profile_factory,
                self.rng,
                self.settings,
                self.operator_model,
                self._types,
                sample_actions=fresh,
                screen=self.screen,
            )
        else:
            for action, table in tables.items():
                if len(table) >= self.settings.m:
                    if action not in self.profiles:
                        self.profiles[action] = self.profile_factory()
                    profile = self.profiles[action]
                    profile.fit(table, active_features(self.domain, KIND_OF_ACTION[action]))
            result = discover(
                tables,
                self.domain,
                self.profile_factory,
                self.rng,
                self.settings,
                profiles=self.profiles,
                sample_actions=fresh,
                screen=self.screen,
            )
        if not result.accepted:
            if result.action is not None and result.evaluated:
                self._rejected_at[result.action] = len(tables[result.action])
            return result
        result = self._pruned(result, tables)
        if grouped or result.action is None:
            return result
        everyone = sorted({str(o) for o in tables[result.action].operator})
        return replace(result, explains=(f"all={'+'.join(everyone)}",))
