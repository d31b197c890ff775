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
        k: candidates trained and validated per pass (the conference paper used 1, the journal 3), by
            discrimination score; up to k more that explain the action's rows best join them
            (:func:`~multicas.discovery.ties.to_validate`).
        alpha: minimum validation-accuracy gain of D* over the current profile.
        significance: the gain must also be significant: D* is accepted only when McNemar's exact
            one-sided test (a sign test on the rows of ``evidence`` where the two profiles' correctness
            differs, ``p = P(Binomial(b + c, 1/2) >= b)`` with ``b`` rows only D* gets right and ``c`` rows
            only the current profile gets right) gives ``p <= significance``. None (the default) uses
            ``delta``, the algorithm's confidence 1 - delta. Must lie in (0, 0.5): a net gain of one row has
            p = 1/2 and is therefore never accepted; at 0.1, at least four rows must improve (and more when
            some get worse).
        train_fraction: share of the action's rows used for training (the rest validates).
        pairs: also consider cross products of two inactive features.
        try_all: an extension, off by default (the paper validates D* only): validate the evaluated
            candidates in the order of step 5 (validation accuracy, then the tie rule of
            :mod:`multicas.discovery.ties`) and accept the first that passes every check.
        validate_on: "context" (default) measures the accuracies on the validation rows of the sampled
            indiscriminate state's context, the rows D is meant to discriminate; "action" measures them on
            every validation row of the action. Over the whole action, the rows of contexts that are
            already predicted well dilute the gain (on pyCAS's campus a door feature gained 0.000 over all
            door rows while it turned its ambiguous region from 50% to 100% correct). Falls back to
            "action" when the context has fewer than ``min_validation_rows`` validation rows.
        min_validation_rows: see ``validate_on``. None (the default) is the fewest rows on which the
            significance test can succeed at all (the smallest n with 2^-n <= significance: 4 at 0.1);
            on fewer context rows the context could never show a significant gain. A small context above
            that minimum is safe to validate on: the test, not a row count, decides whether it suffices.
        parsimony: "single features are preferred on ties", made precise: a winning pair gives way to one of
            its two features when that feature alone is within ``alpha`` of the pair's validation accuracy.
        tie_patience: candidates that discriminate the sampled context equally (a proxy that maps one-to-one
            onto the cause there, as street onto visibility in one region) are told apart by the action's
            other rows: the rows one of them predicts right held out and the other does not. While the
            leader's advantage there is not significant (the sign test at ``level``), fewer than ``m`` rows
            tell them apart and the sampled context has fewer than ``tie_patience * m`` rows, the pass is
            deferred (rejected as undecided, so it is tried again on more answers) instead of letting one
            row decide. Past that patience, a tie that no row breaks (0 rows tell them apart) still waits
            while the two group the action's training rows into different cells: the robots' answers reach
            contexts where the candidates differ, so answers that tell them apart can come. Only a tie the
            answers cannot break (the two group every row alike, as features that coincide wherever the
            robots ask do) or a few rows can (not significantly) goes to the tie rule of
            :mod:`multicas.discovery.ties`. 0 defers only the first kind.
        evidence: the rows the significance test counts. "all" (default): the validation rows, judged by the
            profiles trained on the training rows, AND the training rows of the same scope (the sampled
            context's with ``validate_on="context"``, else the action's), each judged by a leave-one-out
            counts profile (:func:`~multicas.discovery.scoring.loo_correct`: the majority answer of the other
            rows of its cell, with D and without): every row of the scope is predicted once without itself.
            "holdout": the validation rows only, as the paper validates. A context of 36 answers split
            75/25 leaves 6 validation rows, on which even a cause is rarely significant (3 better and 1
            worse: p = 0.31); the pass was then not retried until the action had 10% more answers, and
            crosswalk visibility went undiscovered in 3 of 10 reference trials. ``alpha`` is still
            measured on the validation rows, with the trained profiles. The training rows also ranked D
            (its discrimination score), so their part of the evidence favours the leader; it is never
            enough alone (``alpha`` needs a validation gain, and the other checks still apply), and on the
            reproduction's random tasks the distractor trials did not grow (2 and 0 of 10 with
            "holdout", 1 and 0 with "all").
        prune: discovery can be undone: after accepting D, every feature of the same kind that an earlier
            pass added (never a campus's initial feature, never D itself, never a global feature) is
            dropped again when the action's answers, each held out, are predicted at least as well
            without it (:func:`~multicas.discovery.checks.redundant_features`). A proxy that matched
            the cause in the first region the robots saw (door colour for size in one building) was
            accepted before the cause could be told apart from it; once the cause is in too, the proxy
            explains nothing the cause does not, and it goes.
        ambiguity_odds: the prior odds of *ambiguous* against *consistent* with which the "no new
            indiscriminate states" check judges contexts of any size (a Bayesian comparison of P(yes) inside
            and outside the band; see :mod:`multicas.discovery.checks` and
            :func:`multicas.discovery.checks.newly_indiscriminate`).
    """

    m: int = 30
    delta: float = 0.1
    k: int = 1
    alpha: float = 0.1
    significance: float | None = None
    train_fraction: float = 0.75
    pairs: bool = True
    try_all: bool = False
    validate_on: str = "context"
    min_validation_rows: int | None = None
    parsimony: bool = True
    ambiguity_odds: float = 1.0
    tie_patience: float = 3.0
    evidence: str = "all"
    prune: bool = True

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
        if self.significance is not None and not 0.0 < self.significance < 0.5:
            raise ConfigError(
                f"DiscoverySettings.significance: must lie in (0, 0.5) or be None (= delta), got {self.significance!r}"
            )
        rows = self.min_validation_rows
        if rows is not None and (not isinstance(rows, int) or isinstance(rows, bool) or rows < 1):
            raise ConfigError(f"DiscoverySettings.min_validation_rows: expected None or an integer >= 1, got {rows!r}")
        if self.evidence not in ("all", "holdout"):
            raise ConfigError(f"DiscoverySettings.evidence: 'all' or 'holdout', got {self.evidence!r}")
        if self.validate_on not in ("context", "action"):
            raise ConfigError(f"DiscoverySettings.validate_on: 'context' or 'action', got {self.validate_on!r}")
        if not 0.0 < self.train_fraction < 1.0:
            raise ConfigError(f"DiscoverySettings.train_fraction: must lie in (0, 1), got {self.train_fraction!r}")
        if not self.tie_patience >= 0.0:
            raise ConfigError(f"DiscoverySettings.tie_patience: must be >= 0, got {self.tie_patience!r}")
        if not self.ambiguity_odds > 0.0:
            raise ConfigError(f"DiscoverySettings.ambiguity_odds: must be > 0, got {self.ambiguity_odds!r}")

    @property
    def level(self) -> float:
        """The significance level of the gain test: ``significance``, or ``delta`` when that is None."""
        return self.delta if self.significance is None else self.significance

    @property
    def context_rows(self) -> int:
        """The fewest context validation rows ``validate_on="context"`` uses (see ``min_validation_rows``)."""
        if self.min_validation_rows is not None:
            return self.min_validation_rows
        return max(1, math.ceil(math.log2(1.0 / self.level) - 1e-12))


@dataclass(frozen=True, slots=True, kw_only=True)
class DiscoveryResult:
    """The outcome of one pass of Algorithm 1.

    Attributes:
        accepted: whether ``features`` should be added to the active features (see :func:`apply`).
        reason: a one-line human-readable explanation.
        features: the added feature names (empty unless accepted).
        feature_kinds: per added feature, the active-feature key it goes to: the obstacle kind (a global
            feature too, which only that kind's contexts then distinguish).
        kind, action: the obstacle kind and action of the sampled state (None if none was sampled).
        state: the sampled indiscriminate state's key.
        best: the best evaluated discriminator D* (accepted or not).
        score: the discrimination score of ``best``.
        gain: validation accuracy of ``best`` minus that of the current profile.
        accuracy_current, accuracy_new: those two accuracies (NaN when not computed).
        validated_on: "context" or "action": the validation rows the accuracies were measured on.
        validation_rows: how many validation rows that was.
        improved, worsened: validation rows only ``best`` predicts right / only the current profile does.
        p_value: the one-sided exact sign test of ``improved`` against ``worsened`` (NaN when not computed).
        candidates: every candidate with its discrimination score, best first.
        evaluated: (candidate, validation accuracy) of the top-k candidates (after the parsimony rule), in
            the order of step 5, best first.
        broken: the previously discriminate states that ``best`` would make indiscriminate.
        explains: whose answers an accepted discriminator explains: the operators or operator types
            (:mod:`multicas.discovery.groups`), or every operator of the action when discovery pools them.
        removed: features of the same kind that earlier passes added and that ``features`` makes redundant
            (:func:`~multicas.discovery.checks.redundant_features`); :func:`apply` drops them.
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
    validated_on: str = ""
    validation_rows: int = 0
    improved: int = 0
    worsened: int = 0
    p_value: float = math.nan
    candidates: tuple[tuple[Candidate, float], ...] = ()
    evaluated: tuple[tuple[Candidate, float], ...] = ()
    broken: tuple[StateKey, ...] = ()
    explains: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
