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
feature spaces, so any campus file (and any global feature) works. Deviations from the reference code
(pycas-notes.md sections 6 and 10) are deliberate: scoring uses the sampled state's context rows (not the
whole action data set), the split is seeded, the current profile never sees validation rows, and the
"no new indiscriminate states" check is implemented.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from multicas.campus import GLOBAL, Campus
from multicas.domain import DomainModel, FeatureSet, StateKey, normalise_features
from multicas.errors import ConfigError
from multicas.feedback import (
    KIND_OF_ACTION,
    FeedbackLog,
    FeedbackProfile,
    FeedbackTable,
    feedback_array,
    state_codes,
)
from multicas.types import ACTION_INDEX, Signal

logger = logging.getLogger(__name__)

#: Signal indicator order of the discrimination matrix (column j = signal j).
SIGNAL_COLUMNS: tuple[Signal, ...] = (Signal.APPROVE, Signal.DISAPPROVE, Signal.NONE, Signal.OVERRIDE)

#: Above this many (value x signal) cells a candidate is counted with np.unique instead of bincount.
_BINCOUNT_LIMIT = 1 << 22

ProfileFactory = Callable[[], FeedbackProfile]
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


# -- feature spaces --------------------------------------------------------------------------------


def active_features(domain: DomainModel, kind: str) -> tuple[str, ...]:
    """The active features at an obstacle of ``kind``: the kind's own, then the global ones."""
    return (*domain.active[kind], *domain.active[GLOBAL])


def inactive_features(domain: DomainModel, kind: str) -> tuple[str, ...]:
    """The complete features of ``kind`` (globals included) that ``domain`` does not use, in campus order."""
    active = set(active_features(domain, kind))
    return tuple(f for f in domain.campus.kind_features(kind) if f not in active)


def candidate_sets(domain: DomainModel, kind: str, pairs: bool = True) -> list[Candidate]:
    """Candidate discriminators: every inactive feature, then (if ``pairs``) every pair of them."""
    inactive = inactive_features(domain, kind)
    out: list[Candidate] = [(f,) for f in inactive]
    if pairs:
        out.extend(itertools.combinations(inactive, 2))
    return out


def _ordered(columns: Sequence[str], names: Sequence[str]) -> tuple[str, ...]:
    """``names`` in column order (the order a table and the campus use)."""
    wanted = set(names)
    return tuple(c for c in columns if c in wanted)


def _keys(codes: np.ndarray, cardinality: Sequence[int]) -> np.ndarray:
    """Mixed-radix integer per row of codes (-1 = unknown gets its own digit)."""
    key = np.zeros(codes.shape[0], dtype=np.int64)
    for j, card in enumerate(cardinality):
        key = key * (card + 1) + (codes[:, j].astype(np.int64) + 1)
    return key


def context_counts(table: FeedbackTable, features: Sequence[str], query: np.ndarray) -> np.ndarray:
    """How many rows of ``table`` (levels pooled) match each row of ``query`` (codes over ``features``)."""
    query = np.asarray(query)
    if len(table) == 0 or query.shape[0] == 0:
        return np.zeros(query.shape[0], dtype=np.int64)
    idx = table.column_indices(features)
    card = [table.cardinality[i] for i in idx]
    uniq, counts = np.unique(_keys(table.codes[:, idx], card), return_counts=True)
    qkeys = _keys(query, card)
    pos = np.clip(np.searchsorted(uniq, qkeys), 0, len(uniq) - 1)
    return np.where(uniq[pos] == qkeys, counts[pos], 0)


def _tables(source: FeedbackLog | Mapping[str, FeedbackTable]) -> dict[str, FeedbackTable]:
    if isinstance(source, FeedbackLog):
        return {action: source.table(action) for action in KIND_OF_ACTION}
    return dict(source)


def _indiscriminate(p1: np.ndarray, p2: np.ndarray, delta: float) -> np.ndarray:
    """At level 1 or level 2, no signal has probability above 1 - delta."""
    bound = 1.0 - delta + 1e-12
    return (np.maximum(p1, 1.0 - p1) <= bound) | (np.maximum(p2, 1.0 - p2) <= bound)


# -- step 1: indiscriminate states -----------------------------------------------------------------


def indiscriminate_states(
    domain: DomainModel,
    feedback: np.ndarray | Mapping[str, FeedbackProfile],
    tables: FeedbackLog | Mapping[str, FeedbackTable],
    settings: DiscoverySettings,
) -> list[tuple[int, str]]:
    """The indiscriminate obstacle state-actions, as (state number, action), in state order.

    Args:
        domain: the robot's domain model (its active features define the contexts).
        feedback: lambda as :func:`multicas.feedback.feedback_array` returns it, shape
            ``(n_states, n_actions, 2)``, or the profiles per action to compute it from.
        tables: the feedback log or its tables per action.
        settings: ``m`` and ``delta``.
    """
    if not isinstance(feedback, np.ndarray):
        feedback = feedback_array(domain, feedback)
    by_action = _tables(tables)
    out: list[tuple[int, str]] = []
    for action, kind in KIND_OF_ACTION.items():
        a = ACTION_INDEX[action]
        states = np.flatnonzero(domain.obstacle_action == a)
        table = by_action.get(action)
        if states.size == 0 or table is None or len(table) < settings.m:
            continue
        feats = active_features(domain, kind)
        counts = context_counts(table, feats, state_codes(domain, feats, states, kind))
        probs = feedback[states, a, :]
        mask = (counts >= settings.m) & _indiscriminate(probs[:, 0], probs[:, 1], settings.delta)
        out.extend((int(s), action) for s in states[mask])
    out.sort()
    return out


# -- step 2: the split -----------------------------------------------------------------------------


def split(n_rows: int, rng: np.random.Generator, train_fraction: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    """A seeded random split into (training rows, validation rows), each sorted.

    With two rows or more both parts are non-empty.
    """
    if n_rows < 0:
        raise ConfigError(f"split: n_rows must be >= 0, got {n_rows}")
    if not 0.0 < train_fraction < 1.0:
        raise ConfigError(f"split: train_fraction must lie in (0, 1), got {train_fraction!r}")
    perm = rng.permutation(n_rows)
    n_train = round(n_rows * train_fraction)
    if n_rows >= 2:
        n_train = min(max(n_train, 1), n_rows - 1)
    return np.sort(perm[:n_train]), np.sort(perm[n_train:])


# -- step 3: the discrimination matrix -------------------------------------------------------------


def signal_index(table: FeedbackTable, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
    """The observed signal of each row as an index into :data:`SIGNAL_COLUMNS`."""
    level = table.level[rows].astype(np.int64)
    return (level - 1) * 2 + (~table.yes[rows]).astype(np.int64)


def discrimination_scores(
    table: FeedbackTable, rows: np.ndarray | slice, candidates: Sequence[Candidate]
) -> np.ndarray:
    """The discrimination-matrix score of each candidate on the selected rows of ``table``.

    Each candidate (one feature, or the cross product of several) is one-hot encoded over the values
    observed in the rows; the Pearson correlation of every value indicator with every signal indicator
    (approve, disapprove, none, override as observed) is taken; the score is the sum over values of the
    largest |correlation| of the value's row, divided by the number of values. A constant indicator
    has correlation 0. Computed from the (value x signal) contingency table, so it is O(rows) per
    candidate. No rows gives 0 for every candidate.
    """
    sig = signal_index(table, rows)
    n = sig.shape[0]
    scores = np.zeros(len(candidates))
    if n == 0:
        return scores
    codes = table.codes[rows]
    p = np.bincount(sig, minlength=4).astype(float) / n
    sig_sd = np.sqrt(p * (1.0 - p))
    shifted: dict[int, np.ndarray] = {}
    for c, names in enumerate(candidates):
        idx = table.column_indices(names)
        key = np.zeros(n, dtype=np.int64)
        size = 1
        for j in idx:
            col = shifted.get(j)
            if col is None:
                col = shifted[j] = codes[:, j].astype(np.int64) + 1
            radix = table.cardinality[j] + 1
            key = key * radix + col
            size *= radix
        if size * 4 <= _BINCOUNT_LIMIT:
            joint = np.bincount(key * 4 + sig, minlength=size * 4).reshape(size, 4)
            joint = joint[joint.sum(axis=1) > 0]
        else:
            _, inverse = np.unique(key, return_inverse=True)
            joint = np.zeros((int(inverse.max()) + 1, 4))
            np.add.at(joint, (inverse, sig), 1.0)
        q = joint.sum(axis=1) / n
        cov = joint / n - q[:, None] * p[None, :]
        denom = np.sqrt(q * (1.0 - q))[:, None] * sig_sd[None, :]
        corr = np.divide(cov, denom, out=np.zeros_like(cov), where=denom > 1e-12)
        scores[c] = np.abs(corr).max(axis=1).sum() / len(q)
    return scores


def rank_candidates(candidates: Sequence[Candidate], scores: np.ndarray) -> list[tuple[Candidate, float]]:
    """Candidates with their scores, best first; ties go to fewer features, then to the given order."""
    order = sorted(range(len(candidates)), key=lambda i: (-round(float(scores[i]), 12), len(candidates[i]), i))
    return [(tuple(candidates[i]), float(scores[i])) for i in order]


# -- steps 4-5: accuracy and the "no new indiscriminate states" check -------------------------------


def accuracy(profile: FeedbackProfile, table: FeedbackTable, rows: np.ndarray | slice) -> float:
    """Share of the selected rows whose answer the profile predicts (yes when P(yes) >= 0.5); NaN if none."""
    yes = table.yes[rows]
    if yes.shape[0] == 0:
        return math.nan
    idx = table.column_indices(profile.features)
    p = profile.predict_yes(table.codes[rows][:, idx], table.level[rows])
    return float(np.mean((p >= 0.5) == yes))


def _refined_values(domain: DomainModel, state: int, added: Sequence[str]) -> list[dict[str, str]]:
    """The state's active values extended by ``added``: the cell's fixed values, every global value."""
    campus = domain.campus
    values = domain.features(state)
    _, row, col, _, _ = domain.states[state]
    fixed = campus.obstacles[(row, col)].features
    globals_ = [f for f in added if f in campus.global_features]
    for f in added:
        if f not in campus.global_features:
            values[f] = fixed[f]
    combos = itertools.product(*(campus.global_features[f] for f in globals_))
    return [{**values, **dict(zip(globals_, combo, strict=True))} for combo in combos]


def _codes(campus: Campus, kind: str, features: Sequence[str], rows: Sequence[Mapping[str, str]]) -> np.ndarray:
    lookups = [{v: i for i, v in enumerate(campus.feature_values(kind, f))} for f in features]
    out = np.empty((len(rows), len(features)), dtype=np.int16)
    for i, values in enumerate(rows):
        for j, f in enumerate(features):
            out[i, j] = lookups[j].get(values.get(f, ""), -1)
    return out


def newly_indiscriminate(
    domain: DomainModel,
    table: FeedbackTable,
    current: FeedbackProfile,
    new: FeedbackProfile,
    settings: DiscoverySettings,
) -> np.ndarray:
    """The states a discriminator would make indiscriminate (the second validation check).

    A state of ``table``'s action is *previously discriminate* when its context (the domain's active
    features) has at least ``m`` rows of ``table`` and ``current`` predicts it discriminately at both
    levels. The discriminator is ``new.features`` minus the active features. It breaks such a state when
    one of its refined states (same cell, heading and dynamic value, the context extended by the
    discriminator's values: the cell's fixed values, every value of an added global feature) has at
    least ``m`` rows and is indiscriminate under ``new``.

    Returns:
        The broken state numbers, sorted.
    """
    action = table.action
    kind = KIND_OF_ACTION[action]
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX[action])
    feats = active_features(domain, kind)
    added = tuple(f for f in new.features if f not in feats)
    if states.size == 0 or len(table) < settings.m:
        return np.empty(0, dtype=np.int64)
    campus = domain.campus
    base = [domain.features(int(s)) for s in states]
    counts = context_counts(table, feats, _codes(campus, kind, feats, base))
    cur = _codes(campus, kind, current.features, base)
    ones = np.ones(len(states), dtype=np.int64)
    p1 = current.predict_yes(cur, ones)
    p2 = current.predict_yes(cur, 2 * ones)
    before = (counts >= settings.m) & ~_indiscriminate(p1, p2, settings.delta)
    owners: list[int] = []
    refined: list[dict[str, str]] = []
    for i in np.flatnonzero(before):
        for values in _refined_values(domain, int(states[i]), added):
            owners.append(int(i))
            refined.append(values)
    if not refined:
        return np.empty(0, dtype=np.int64)
    finer = _ordered(table.columns, (*feats, *added))
    counts_new = context_counts(table, finer, _codes(campus, kind, finer, refined))
    codes_new = _codes(campus, kind, new.features, refined)
    ones = np.ones(len(refined), dtype=np.int64)
    q1 = new.predict_yes(codes_new, ones)
    q2 = new.predict_yes(codes_new, 2 * ones)
    bad = (counts_new >= settings.m) & _indiscriminate(q1, q2, settings.delta)
    return np.unique(states[np.asarray(owners, dtype=np.int64)[bad]])


# -- the pass --------------------------------------------------------------------------------------


def _feature_kinds(campus: Campus, kind: str, names: Sequence[str]) -> tuple[str, ...]:
    return tuple(GLOBAL if f in campus.global_features else kind for f in names)


def _broken_by(
    domain: DomainModel,
    tables: Mapping[str, FeedbackTable],
    action: str,
    train_table: FeedbackTable,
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
    where = {"kind": kind, "action": action, "state": domain.states[state]}
    cands = candidate_sets(domain, kind, settings.pairs)
    if not cands:
        return DiscoveryResult(accepted=False, reason=f"no inactive {kind} feature left", **where)
    train, val = split(len(table), rng, settings.train_fraction)
    if train.size == 0 or val.size == 0:
        return DiscoveryResult(accepted=False, reason="too few rows to split", **where)
    feats = active_features(domain, kind)
    here = state_codes(domain, feats, np.array([state]), kind)[0]
    feat_idx = table.column_indices(feats)
    ctx = train[(table.codes[train][:, feat_idx] == here).all(axis=1)]
    val_ctx = val[(table.codes[val][:, feat_idx] == here).all(axis=1)]
    if settings.validate_on == "context" and len(val_ctx) >= settings.min_validation_rows:
        val = val_ctx
    ranked = rank_candidates(cands, discrimination_scores(table, ctx, cands))
    top = [(d, s) for d, s in ranked if s > 0.0][: settings.k]
    where["candidates"] = tuple(ranked)
    if not top:
        return DiscoveryResult(accepted=False, reason="no candidate correlates with the feedback here", **where)
    train_table = table.subset(train)
    current = profile_factory().fit(train_table, feats)
    acc_current = accuracy(current, table, val)
    fitted: list[tuple[Candidate, float, float, FeedbackProfile]] = []
    for d, s in top:
        prof = profile_factory().fit(train_table, _ordered(table.columns, (*feats, *d)))
        fitted.append((d, s, accuracy(prof, table, val), prof))
    if settings.parsimony:
        fitted = _prefer_singles(fitted, ranked, train_table, table, val, feats, profile_factory, settings.alpha)
    where["evaluated"] = tuple((d, acc) for d, _, acc, _ in fitted)
    order = sorted(range(len(fitted)), key=lambda i: (-fitted[i][2], i))
    rejected: list[DiscoveryResult] = []
    for i in order if settings.try_all else order[:1]:
        d, s, acc, prof = fitted[i]
        gain = acc - acc_current
        info = {"best": d, "score": s, "gain": gain, "accuracy_current": acc_current, "accuracy_new": acc}
        if gain < settings.alpha - 1e-12:
            rejected.append(
                DiscoveryResult(
                    accepted=False,
                    reason=f"{'+'.join(d)}: accuracy gain {gain:.3f} < alpha {settings.alpha}",
                    **where,
                    **info,
                )
            )
            break  # the remaining candidates have no higher accuracy
        broken = _broken_by(domain, tables, action, train_table, current, prof, d, profile_factory, rng, settings)
        if broken.size:
            rejected.append(
                DiscoveryResult(
                    accepted=False,
                    reason=f"{'+'.join(d)}: would make {broken.size} discriminate state(s) indiscriminate",
                    broken=tuple(domain.states[int(b)] for b in broken),
                    **where,
                    **info,
                )
            )
            continue
        logger.info("discovery: add %s for %s (accuracy %.3f -> %.3f)", d, action, acc_current, acc)
        return DiscoveryResult(
            accepted=True,
            reason=f"{'+'.join(d)}: accuracy {acc_current:.3f} -> {acc:.3f}",
            features=d,
            feature_kinds=_feature_kinds(domain.campus, kind, d),
            **where,
            **info,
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
