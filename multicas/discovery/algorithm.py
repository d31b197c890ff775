"""Feature discovery: Algorithm 1 of the seed paper ("Improving Competence"), as pure functions.

One pass of :func:`discover`:

1. find the *indiscriminate* obstacle state-actions (:func:`indiscriminate_states`): at least ``m``
   feedback rows on the state's active-feature context (levels pooled) and, at level 1 or at level 2,
   no signal predicted with probability above ``1 - delta``; sample one uniformly;
2. split the feedback of its action into training and validation rows (:func:`split`, seeded);
3. score every inactive feature of the state's kind (global features included) and every pair of them
   by the *discrimination matrix* on the state's context rows of the training split
   (:func:`discrimination_scores`), and keep the top ``k``;
4. train a profile on active + D for each, and the current profile (active features only) on the SAME
   training rows; compare their accuracies on the validation rows; take the best D*;
5. accept D* only if it gains at least ``alpha`` accuracy AND turns no previously discriminate state
   indiscriminate (:func:`newly_indiscriminate`); :func:`apply` then adds it to the active features.

Nothing here names a campus feature: candidates, contexts and refinements are read off the campus's
feature spaces, so any campus file (and any global feature) works. Deviations from the reference implementation
(pyCAS) are deliberate: scoring uses the sampled state's context rows (not the
whole action data set), the split is seeded, the current profile never sees validation rows, and the
"no new indiscriminate states" check is implemented.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from multicas.campus import GLOBAL, Campus
from multicas.discovery.checks import _tables, accuracy, indiscriminate_states, newly_indiscriminate, split
from multicas.discovery.scoring import _ordered, active_features, candidate_sets, discrimination_scores, rank_candidates
from multicas.discovery.types import Candidate, DiscoveryResult, DiscoverySettings, ProfileFactory
from multicas.domain import DomainModel, FeatureSet, normalise_features
from multicas.feedback import KIND_OF_ACTION, FeedbackLog, FeedbackProfile, FeedbackTable, state_codes
from multicas.types import ACTION_INDEX

logger = logging.getLogger(__name__)


def _feature_kinds(campus: Campus, kind: str, names: Sequence[str]) -> tuple[str, ...]:
    return tuple(GLOBAL if f in campus.global_features else kind for f in names)


def _broken_by(
    domain: DomainModel,
    tables: Mapping[str, FeedbackTable],
    action: str,
    current: FeedbackProfile,
    new: FeedbackProfile,
    added: Candidate,
    profile_factory: ProfileFactory,
    rng: np.random.Generator,
    settings: DiscoverySettings,
) -> np.ndarray:
    """States broken by ``added``: in the sampled action, and, for a global feature, in every other action."""
    broken = [newly_indiscriminate(domain, tables[action], current, new, settings)]
    if any(f in domain.campus.global_features for f in added):
        for other, kind in KIND_OF_ACTION.items():
            table = tables.get(other)
            if other == action or table is None or len(table) < settings.m:
                continue
            if not (domain.obstacle_action == ACTION_INDEX[other]).any():
                continue
            train, _ = split(len(table), rng, settings.train_fraction)
            sub = table.subset(train)
            feats = active_features(domain, kind)
            cur_o = profile_factory().fit(sub, feats)
            new_o = profile_factory().fit(sub, _ordered(table.columns, (*feats, *added)))
            broken.append(newly_indiscriminate(domain, table, cur_o, new_o, settings))
    return np.unique(np.concatenate(broken))


def _prefer_singles(
    fitted: list[tuple[Candidate, float, float, FeedbackProfile]],
    ranked: Sequence[tuple[Candidate, float]],
    train_table: FeedbackTable,
    table: FeedbackTable,
    val: np.ndarray,
    feats: Sequence[str],
    profile_factory: ProfileFactory,
    alpha: float,
) -> list[tuple[Candidate, float, float, FeedbackProfile]]:
    """Drop a winning pair when one of its own features alone is within ``alpha`` of it (repeatedly).

    A pair is a cross product of two features; it should be added only if it explains the feedback clearly
    better (by the margin alpha that any discriminator must gain) than each of its features on its own.
    Otherwise a causal feature drags a correlated distractor in with it ("visibility+street"). Singles that
    were not among the top k are fitted here.
    """
    fitted = list(fitted)
    scores = dict(ranked)
    while True:
        best = max(fitted, key=lambda t: t[2])
        pair, pair_acc = best[0], best[2]
        if len(pair) < 2:
            return fitted
        singles = []
        for f in pair:
            known = next((t for t in fitted if t[0] == (f,)), None)
            if known is None:
                prof = profile_factory().fit(train_table, _ordered(table.columns, (*feats, f)))
                known = ((f,), scores.get((f,), 0.0), accuracy(prof, table, val), prof)
            singles.append(known)
        single = max(singles, key=lambda t: (t[2], t[1]))
        if single[2] < pair_acc - alpha + 1e-12:
            return fitted
        fitted = [t for t in fitted if t[0] not in (pair, single[0])] + [single]


def discover(
    log: FeedbackLog | Mapping[str, FeedbackTable],
    domain: DomainModel,
    profile_factory: ProfileFactory,
    rng: np.random.Generator,
    settings: DiscoverySettings | None = None,
    *,
    profiles: Mapping[str, FeedbackProfile] | None = None,
) -> DiscoveryResult:
    """One pass of Algorithm 1 (see the module docstring); never raises for empty or tiny data.

    Args:
        log: the feedback log (or its tables per action).
        domain: the current domain model (its active features are the active feature space).
        profile_factory: builds an unfitted profile (e.g. ``lambda: GA2MProfile(seed=7)``).
        rng: the pass's randomness (state sample and split).
        settings: Algorithm 1's parameters (defaults: :class:`DiscoverySettings`).
        profiles: the current profiles per action, fitted on all rows with the active features, used to
            find indiscriminate states; an action without one (with >= m rows) gets one fitted here
            with ``profile_factory``.
    """
    settings = DiscoverySettings() if settings is None else settings
    tables = _tables(log)
    given = dict(profiles or {})
    profiles = {
        action: given[action]
        if action in given
        else profile_factory().fit(table, active_features(domain, KIND_OF_ACTION[action]))
        for action, table in tables.items()
        if len(table) >= settings.m or action in given
    }
    found = indiscriminate_states(domain, profiles, tables, settings)
    if not found:
        return DiscoveryResult(accepted=False, reason=f"no indiscriminate state with >= {settings.m} feedback rows")
    state, action = found[int(rng.integers(len(found)))]
    kind = KIND_OF_ACTION[action]
    table = tables[action]
    # Every result from here on names the sampled state; later fields are filled in as they are known.
    where = DiscoveryResult(accepted=False, reason="", kind=kind, action=action, state=domain.states[state])
    cands = candidate_sets(domain, kind, settings.pairs)
    if not cands:
        return replace(where, reason=f"no inactive {kind} feature left")
    train, val = split(len(table), rng, settings.train_fraction)
    if train.size == 0 or val.size == 0:
        return replace(where, reason="too few rows to split")
    feats = active_features(domain, kind)
    here = state_codes(domain, feats, np.array([state]), kind)[0]
    feat_idx = table.column_indices(feats)
    ctx = train[(table.codes[train][:, feat_idx] == here).all(axis=1)]
    val_ctx = val[(table.codes[val][:, feat_idx] == here).all(axis=1)]
    if settings.validate_on == "context" and len(val_ctx) >= settings.min_validation_rows:
        val = val_ctx
    ranked = rank_candidates(cands, discrimination_scores(table, ctx, cands))
    top = [(d, s) for d, s in ranked if s > 0.0][: settings.k]
    where = replace(where, candidates=tuple(ranked))
    if not top:
        return replace(where, reason="no candidate correlates with the feedback here")
    train_table = table.subset(train)
    current = profile_factory().fit(train_table, feats)
    acc_current = accuracy(current, table, val)
    fitted: list[tuple[Candidate, float, float, FeedbackProfile]] = []
    for d, s in top:
        prof = profile_factory().fit(train_table, _ordered(table.columns, (*feats, *d)))
        fitted.append((d, s, accuracy(prof, table, val), prof))
    if settings.parsimony:
        fitted = _prefer_singles(fitted, ranked, train_table, table, val, feats, profile_factory, settings.alpha)
    where = replace(where, evaluated=tuple((d, acc) for d, _, acc, _ in fitted))
    order = sorted(range(len(fitted)), key=lambda i: (-fitted[i][2], i))
    rejected: list[DiscoveryResult] = []
    for i in order if settings.try_all else order[:1]:
        d, s, acc, prof = fitted[i]
        gain = acc - acc_current
        scored = replace(where, best=d, score=s, gain=gain, accuracy_current=acc_current, accuracy_new=acc)
        if gain < settings.alpha - 1e-12:
            rejected.append(replace(scored, reason=f"{'+'.join(d)}: accuracy gain {gain:.3f} < alpha {settings.alpha}"))
            break  # the remaining candidates have no higher accuracy
        broken = _broken_by(domain, tables, action, current, prof, d, profile_factory, rng, settings)
        if broken.size:
            rejected.append(
                replace(
                    scored,
                    reason=f"{'+'.join(d)}: would make {broken.size} discriminate state(s) indiscriminate",
                    broken=tuple(domain.states[int(b)] for b in broken),
                )
            )
            continue
        logger.info("discovery: add %s for %s (accuracy %.3f -> %.3f)", d, action, acc_current, acc)
        return replace(
            scored,
            accepted=True,
            reason=f"{'+'.join(d)}: accuracy {acc_current:.3f} -> {acc:.3f}",
            features=d,
            feature_kinds=_feature_kinds(domain.campus, kind, d),
        )
    logger.info("discovery: rejected (%s)", rejected[0].reason)
    return rejected[0]


def apply(active: FeatureSet, result: DiscoveryResult, campus: Campus | None = None) -> dict[str, tuple[str, ...]]:
    """The active features after ``result``: unchanged unless accepted, else with its features added.

    Kind features go to ``active[kind]``, global ones to ``active["global"]``. With ``campus`` the result
    is validated and put in campus order (:func:`multicas.domain.normalise_features`).
    """
    out = {key: tuple(names) for key, names in active.items()}
    if result.accepted:
        for name, key in zip(result.features, result.feature_kinds, strict=True):
            if name not in out.get(key, ()):
                out[key] = (*out.get(key, ()), name)
    if campus is not None:
        out = normalise_features(campus, out)
    return out
