"""The tests Algorithm 1 makes on feedback: indiscriminate states (step 1), the seeded split (step 2),
validation accuracy and the "no new indiscriminate states" check (steps 4 and 5)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np

from multicas.campus import Campus
from multicas.discovery.scoring import _ordered, active_features
from multicas.discovery.types import DiscoverySettings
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
