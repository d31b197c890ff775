"""The tests Algorithm 1 makes on feedback: indiscriminate states (step 1), the seeded split (step 2),
validation accuracy, the significance of a gain and the "no new indiscriminate states" check (steps 4-6),
and the one that undoes a discovery (:func:`redundant_features`: an earlier feature the new one makes
redundant).

Significance (:func:`sign_test`): a discriminator's gain is measured on the same validation rows as the
current profile's, so the two are paired. Only the rows where their correctness differs carry evidence:
``b`` rows the new profile gets right and the current one wrong, ``c`` the reverse. Under "no
improvement" each of those ``b + c`` rows is as likely to go either way, so the one-sided exact p-value
(McNemar's exact test, a sign test) is ``P(Binomial(b + c, 1/2) >= b)``. A net gain of one row
(``b = c + 1``) has p = 1/2 exactly.

Credible ambiguity (:func:`credibly_ambiguous`): with ``n`` answers at a level of a context, ``y`` of
them yes, two hypotheses are compared. *Consistent*: P(yes) lies outside the band ``[delta, 1 - delta]``
(a human who answers by the context's features, up to noise of less than ``delta``); *ambiguous*: it lies
in the band, where Definition 1 calls a state indiscriminate. Each spreads P(yes) uniformly over its
region, so its likelihood is the binomial's average over the region, a difference of regularized
incomplete beta functions of Beta(y + 1, n - y + 1). The context is credibly ambiguous at that level when
the posterior probability of *ambiguous* is at least ``1 - delta`` (prior odds ``ambiguity_odds``, 1 by
default). No answers leave the prior (1/2), so an unseen context is never credibly ambiguous. A single
disagreement is not enough on few answers: 1 yes in 2 gives 0.81, 1 yes in 4 gives 0.74 (a 5%-noise
operator gives one stray answer in a handful often, and a discriminator that splits a consistent context
puts such a stray in a small piece by chance), while 2 yes in 4 gives 0.94 and 3 in 10 gives 0.93 (2 in
10 gives 0.72). A single posterior Beta(a + y, a + n - y) put 0.944 of its mass on the band after 1 yes in 2, so every
stray answer in a small refined context blocked a discriminator (door size, crosswalk visibility).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from fractions import Fraction

import numpy as np
from scipy.special import betainc

from multicas.campus import Campus
from multicas.discovery import ties
from multicas.discovery.scoring import _ordered, active_features, cell_keys, context_keys, loo_correct
from multicas.discovery.types import Candidate, DiscoverySettings
from multicas.domain import DomainModel
from multicas.errors import ConfigError
from multicas.feedback import (
    KIND_OF_ACTION,
    FeedbackLog,
    FeedbackProfile,
    FeedbackTable,
    feedback_array,
    state_codes,
)
from multicas.types import ACTION_INDEX


def context_counts(table: FeedbackTable, features: Sequence[str], query: np.ndarray) -> np.ndarray:
    """How many rows of ``table`` (levels pooled) match each row of ``query`` (codes over ``features``)."""
    query = np.asarray(query)
    if len(table) == 0 or query.shape[0] == 0:
        return np.zeros(query.shape[0], dtype=np.int64)
    idx = table.column_indices(features)
    card = [table.cardinality[i] for i in idx]
    uniq, counts = np.unique(context_keys(table.codes[:, idx], card), return_counts=True)
    qkeys = context_keys(query, card)
    pos = np.clip(np.searchsorted(uniq, qkeys), 0, len(uniq) - 1)
    return np.where(uniq[pos] == qkeys, counts[pos], 0)


def level_counts(table: FeedbackTable, features: Sequence[str], query: np.ndarray) -> np.ndarray:
    """Per row of ``query`` (codes over ``features``), the rows of ``table`` in that context by level.

    Returns:
        Shape ``(len(query), 2, 2)``: ``[i, level - 1] = (answers, yes answers)``.
    """
    query = np.asarray(query)
    out = np.zeros((query.shape[0], 2, 2))
    if len(table) == 0 or query.shape[0] == 0:
        return out
    idx = table.column_indices(features)
    card = [table.cardinality[i] for i in idx]
    uniq, inverse = np.unique(context_keys(table.codes[:, idx], card), return_inverse=True)
    qkeys = context_keys(query, card)
    pos = np.clip(np.searchsorted(uniq, qkeys), 0, len(uniq) - 1)
    hit = uniq[pos] == qkeys
    for slot, level in ((0, 1), (1, 2)):
        sel = table.level == level
        n = np.bincount(inverse[sel], minlength=len(uniq))
        yes = np.bincount(inverse[sel], weights=table.yes[sel].astype(float), minlength=len(uniq))
        out[:, slot, 0] = np.where(hit, n[pos], 0)
        out[:, slot, 1] = np.where(hit, yes[pos], 0)
    return out


def credibly_ambiguous(counts: np.ndarray, delta: float, odds: float = 1.0) -> np.ndarray:
    """Whether each context is credibly ambiguous at level 1 or level 2 (see the module docstring).

    Args:
        counts: ``(n, 2, 2)`` answers and yes answers per level, as :func:`level_counts` returns them.
        delta: the band ``[delta, 1 - delta]`` and the credibility ``1 - delta``.
        odds: the prior odds of *ambiguous* against *consistent*.
    """
    a = counts[:, :, 1] + 1.0
    b = counts[:, :, 0] - counts[:, :, 1] + 1.0
    low, high = betainc(a, b, delta), betainc(a, b, 1.0 - delta)
    ambiguous = odds * (high - low) / (1.0 - 2.0 * delta)
    consistent = (low + (1.0 - high)) / (2.0 * delta)
    posterior = ambiguous / (ambiguous + consistent)
    return np.asarray((posterior >= 1.0 - delta - 1e-12).any(axis=1), dtype=bool)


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


def correct(profile: FeedbackProfile, table: FeedbackTable, rows: np.ndarray | slice) -> np.ndarray:
    """Per selected row, whether the profile predicts its answer (yes when P(yes) >= 0.5)."""
    yes = table.yes[rows]
    if yes.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    idx = table.column_indices(profile.features)
    p = profile.predict_yes(table.codes[rows][:, idx], table.level[rows])
    return np.asarray((p >= 0.5) == yes, dtype=bool)


def accuracy(profile: FeedbackProfile, table: FeedbackTable, rows: np.ndarray | slice) -> float:
    """Share of the selected rows whose answer the profile predicts (yes when P(yes) >= 0.5); NaN if none."""
    right = correct(profile, table, rows)
    return float(np.mean(right)) if right.size else math.nan


def sign_test(new: np.ndarray, current: np.ndarray) -> tuple[int, int, float]:
    """McNemar's exact one-sided test that ``new`` is right more often than ``current`` on the same rows.

    Args:
        new, current: per validation row, whether each profile predicts the row's answer.

    Returns:
        ``(b, c, p)``: rows only ``new`` gets right, rows only ``current`` gets right, and
        ``p = P(Binomial(b + c, 1/2) >= b)`` (1 when ``b = 0``).
    """
    b = int(np.count_nonzero(new & ~current))
    c = int(np.count_nonzero(current & ~new))
    return b, c, binomial_tail(b, b + c)


def binomial_tail(b: int, n: int) -> float:
    """``P(Binomial(n, 1/2) >= b)``, summed in exact integer arithmetic (so one row of net gain is exactly 1/2)."""
    if b <= 0:
        return 1.0
    term, total = 1, 0  # term = C(n, i), from i = n downwards
    for i in range(n, b - 1, -1):
        total += term
        term = term * i // (n - i + 1)
    return float(Fraction(total, 1 << n))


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


def _unsettled(
    table: FeedbackTable,
    profile: FeedbackProfile,
    features: Sequence[str],
    codes: np.ndarray,
    profile_codes: np.ndarray,
    settings: DiscoverySettings,
) -> np.ndarray:
    """Per context: indiscriminate under ``profile`` with >= m rows, or credibly ambiguous on any count."""
    counts = level_counts(table, features, codes)
    ones = np.ones(len(codes), dtype=np.int64)
    p1 = profile.predict_yes(profile_codes, ones)
    p2 = profile.predict_yes(profile_codes, 2 * ones)
    visited = counts[:, :, 0].sum(axis=1) >= settings.m
    definition = visited & _indiscriminate(p1, p2, settings.delta)
    return definition | credibly_ambiguous(counts, settings.delta, settings.ambiguity_odds)


def newly_indiscriminate(
    domain: DomainModel,
    table: FeedbackTable,
    current: FeedbackProfile,
    new: FeedbackProfile,
    settings: DiscoverySettings,
) -> np.ndarray:
    """The states a discriminator would make indiscriminate (the second validation check).

    A context is *unsettled* when it is indiscriminate in the sense of Definition 1 with the visit
    requirement (at least ``m`` rows of ``table``, levels pooled, and the profile predicts no answer with
    probability above ``1 - delta`` at level 1 or level 2), or when its rows, however few, are credibly
    ambiguous (:func:`credibly_ambiguous` with ``delta`` and ``ambiguity_odds``). A state of ``table``'s
    action is *previously discriminate* when its context (the domain's active features) is not unsettled
    under ``current``: a state with few or no rows counts as discriminate unless its rows credibly show
    ambiguity. The discriminator is ``new.features`` minus the active features. It breaks such a state
    when one of its refined states (same cell, heading and dynamic value, the context extended by the
    discriminator's values: the cell's fixed values, every value of an added global feature) is unsettled
    under ``new``. An unseen or barely seen refined context is not credibly ambiguous, so it never blocks
    by itself; a small one whose answers credibly disagree does.

    Returns:
        The broken state numbers, sorted.
    """
    action = table.action
    kind = KIND_OF_ACTION[action]
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX[action])
    feats = active_features(domain, kind)
    added = tuple(f for f in new.features if f not in feats)
    if states.size == 0 or len(table) == 0:
        return np.empty(0, dtype=np.int64)
    campus = domain.campus
    base = [domain.features(int(s)) for s in states]
    codes = _codes(campus, kind, feats, base)
    before = ~_unsettled(table, current, feats, codes, _codes(campus, kind, current.features, base), settings)
    owners: list[int] = []
    refined: list[dict[str, str]] = []
    for i in np.flatnonzero(before):
        for values in _refined_values(domain, int(states[i]), added):
            owners.append(int(i))
            refined.append(values)
    if not refined:
        return np.empty(0, dtype=np.int64)
    finer = _ordered(table.columns, (*feats, *added))
    codes_new = _codes(campus, kind, finer, refined)
    bad = _unsettled(table, new, finer, codes_new, _codes(campus, kind, new.features, refined), settings)
    return np.unique(states[np.asarray(owners, dtype=np.int64)[bad]])


# -- step 3: a tie the data cannot break yet -------------------------------------------------------


def _partitions_differ(
    table: FeedbackTable, rows: np.ndarray, features: Sequence[str], first: Candidate, second: Candidate
) -> bool:
    """Whether ``first`` and ``second`` (each with ``features``) group ``rows`` into different cells: if they
    group them alike, every row is predicted alike by both, held out or not, and no answer in those cells
    can ever tell them apart."""
    keys = [cell_keys(table, (*features, *cand), rows) for cand in (first, second)]
    pairs = np.unique(np.stack(keys, axis=1), axis=0)
    return not (len(pairs) == len(np.unique(keys[0])) == len(np.unique(keys[1])))


def undecided_tie(
    table: FeedbackTable,
    train: np.ndarray,
    features: Sequence[str],
    ranked: Sequence[tuple[Candidate, float]],
    context_rows: int,
    settings: DiscoverySettings,
) -> tuple[str | None, set[Candidate]]:
    """Why the pass must wait for more answers (or None), and the rivals the leader beat significantly.

    See ``tie_patience`` in :class:`DiscoverySettings`.

    The leader ties a rival on the sampled context; the action's training rows that one of them predicts
    right held out and the other does not are the evidence between them. The pass waits while that
    evidence is not significant and fewer than ``m`` rows tell them apart, up to ``tie_patience * m`` rows
    of the sampled context; past that, it waits on a tie no row breaks while the two group the training rows
    differently (answers that break it can still come), and leaves to the tie rule's seeded draw only ties
    the answers cannot break (a street that coincides with visibility wherever the robots ask), or a few
    rows can. Drawing at ``tie_patience * m`` rows whatever the rows said took street for visibility on the
    large campus (seed 2 of the paper's pool: 0 rows told them apart in 170 episodes, the robots crossing
    rarely where they differ). A rival the leader beats significantly there is a proxy of it: step 5 ranks
    it last, so that one validation row cannot put it back in front (with ``try_all`` it is still tried
    if every other candidate fails a check). Rivals that contain the leader or that it contains are the
    parsimony rule's.
    """
    best, score = ranked[0]
    rivals = [
        d for d, s in ranked[1:] if s >= score - ties.TIE_TOLERANCE and not (set(d) <= set(best) or set(best) <= set(d))
    ]
    if not rivals:
        return None, set()
    right = loo_correct(table, train, [best, *rivals], features)
    patient = context_rows < settings.tie_patience * settings.m
    proxies: set[Candidate] = set()
    for rival, rival_right in zip(rivals, right[1:], strict=True):
        b, c, p = sign_test(right[0], rival_right)
        if p <= settings.level:
            proxies.add(rival)
        elif b + c < settings.m and (patient or b + c == 0):
            if patient:
                until = f"deciding by the tie rule from {math.ceil(settings.tie_patience * settings.m)}"
            elif _partitions_differ(table, train, features, best, rival):
                until = "they group the action's rows differently, so answers can still tell them apart"
            else:
                continue
            return (
                f"{'+'.join(best)} and {'+'.join(rival)} discriminate the sampled context equally and the "
                f"action's other rows do not tell them apart yet ({b} rows for the first, {c} for the second, "
                f"p = {p:.3g} > {settings.level}; {context_rows} context rows, {until})"
            ), set()
    return None, proxies


def redundant_features(table: FeedbackTable, active: Sequence[str], earlier: Sequence[str]) -> tuple[str, ...]:
    """The features of ``earlier`` (one kind's features that earlier passes added, oldest first) that the
    rest of ``active`` (that kind's active features, the new discriminator included) makes redundant.

    Each is dropped in turn, oldest first (the order discovery found them in, never a file's), while the
    action's answers, each held out (:func:`~multicas.discovery.scoring.loo_correct`), are predicted right
    at least as often without it as with it.
    """
    rows = np.arange(len(table))
    kept = list(active)
    removed: list[str] = []
    for name in [f for f in earlier if f in kept]:
        without = [f for f in kept if f != name]
        right_with = loo_correct(table, rows, [()], kept)[0]
        right_without = loo_correct(table, rows, [()], without)[0]
        lost, won, _ = sign_test(right_with, right_without)
        if won >= lost:
            kept, removed = without, [*removed, name]
    return tuple(removed)
