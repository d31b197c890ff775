"""The vocabulary of Algorithm 1: its settings, the typed result of one pass, candidate discriminators."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from multicas.domain import StateKey
from multicas.errors import ConfigError
from multicas.feedback import FeedbackProfile

#: Builds an unfitted feedback profile (a fresh one per candidate and pass).
ProfileFactory = Callable[[], FeedbackProfile]
#: A candidate discriminator: one inactive feature, or the cross product of several.
Candidate = tuple[str, ...]


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscoverySettings:
    """Parameters of Algorithm 1.

    Attributes:
        m: minimum feedback rows (levels pooled) on a state's context before it can be indiscriminate.
        delta: a state-action is indiscriminate when, at some level, every signal has probability
            <= 1 - delta. The default 0.1 means a confidence of 0.9; the paper's text says "delta = 0.95",
            which only makes sense as that confidence (1 - delta), not as delta itself.
        k: candidates trained and validated per pass (the conference paper used 1, the journal 3).
        alpha: minimum validation-accuracy gain of D* over the current profile.
        train_fraction: share of the action's rows used for training (the rest validates).
        pairs: also consider cross products of two inactive features.
        try_all: an extension, off by default (the paper validates D* only): validate the evaluated
            candidates in order of validation accuracy and accept the first that passes both checks.
        validate_on: "context" (default) measures the accuracies on the validation rows of the sampled
            indiscriminate state's context, the rows D is meant to discriminate; "action" measures them on
            every validation row of the action. Over the whole action, the rows of contexts that are
            already predicted well dilute the gain (on pyCAS's campus a door feature gained 0.000 over all
            door rows while it turned its ambiguous region from 50% to 100% correct). Falls back to
            "action" when the context has fewer than ``min_validation_rows`` validation rows.
        min_validation_rows: see ``validate_on``.
        parsimony: "single features are preferred on ties", made precise: a winning pair gives way to one of
            its two features when that feature alone is within ``alpha`` of the pair's validation accuracy.
    """

    m: int = 30
    delta: float = 0.1
    k: int = 1
    alpha: float = 0.1
    train_fraction: float = 0.75
    pairs: bool = True
    try_all: bool = False
    validate_on: str = "context"
    min_validation_rows: int = 5
    parsimony: bool = True

    def __post_init__(self) -> None:
        for name in ("m", "k"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"DiscoverySettings.{name}: expected an integer >= 1, got {value!r}")
        if not 0.0 < self.delta < 0.5:
            raise ConfigError(
                f"DiscoverySettings.delta: must lie in (0, 0.5) (a confidence 1 - delta above "
                f"one half), got {self.delta!r}"
            )
        if not 0.0 <= self.alpha < 1.0:
            raise ConfigError(f"DiscoverySettings.alpha: must lie in [0, 1), got {self.alpha!r}")
        if self.validate_on not in ("context", "action"):
            raise ConfigError(f"DiscoverySettings.validate_on: 'context' or 'action', got {self.validate_on!r}")
        if not 0.0 < self.train_fraction < 1.0:
            raise ConfigError(f"DiscoverySettings.train_fraction: must lie in (0, 1), got {self.train_fraction!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscoveryResult:
    """The outcome of one pass of Algorithm 1.

    Attributes:
        accepted: whether ``features`` should be added to the active features (see :func:`apply`).
        reason: a one-line human-readable explanation.
        features: the added feature names (empty unless accepted).
        feature_kinds: per added feature, the active-feature key it goes to (the obstacle kind or "global").
        kind, action: the obstacle kind and action of the sampled state (None if none was sampled).
        state: the sampled indiscriminate state's key.
        best: the best evaluated discriminator D* (accepted or not).
        score: the discrimination score of ``best``.
        gain: validation accuracy of ``best`` minus that of the current profile.
        accuracy_current, accuracy_new: those two accuracies (NaN when not computed).
        candidates: every candidate with its discrimination score, best first.
        evaluated: (candidate, validation accuracy) of the top-k candidates, in rank order.
        broken: the previously discriminate states that ``best`` would make indiscriminate.
    """

    accepted: bool
    reason: str
    features: Candidate = ()
    feature_kinds: tuple[str, ...] = ()
    kind: str | None = None
    action: str | None = None
    state: StateKey | None = None
    best: Candidate = ()
    score: float = 0.0
    gain: float = math.nan
    accuracy_current: float = math.nan
    accuracy_new: float = math.nan
    candidates: tuple[tuple[Candidate, float], ...] = ()
    evaluated: tuple[tuple[Candidate, float], ...] = ()
    broken: tuple[StateKey, ...] = ()
