"""Candidate discriminators, the discrimination matrix and the ranking of step 3 of Algorithm 1.

Candidates are ranked by their discrimination score on the sampled state's context rows (the paper's
rule). Candidates whose scores tie (within :data:`~multicas.discovery.ties.TIE_TOLERANCE`) are ordered
by the rule of :mod:`multicas.discovery.ties`: first by :func:`loo_accuracy`, how well the candidate
predicts every training row of the action given the active features, each row held out (how well it also
explains the action's other contexts), then by fewer values, then by a seeded draw; never by the order in
which the campus declares the features.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from multicas.discovery import ties
from multicas.discovery.types import Candidate
from multicas.domain import DomainModel, kind_features
from multicas.feedback import FeedbackTable
from multicas.types import Signal

#: Signal indicator order of the discrimination matrix (column j = signal j).
SIGNAL_COLUMNS: tuple[Signal, ...] = (Signal.APPROVE, Signal.DISAPPROVE, Signal.NONE, Signal.OVERRIDE)

#: Above this many (value x signal) cells a candidate is counted with np.unique instead of bincount.
_BINCOUNT_LIMIT = 1 << 22


def active_features(domain: DomainModel, kind: str) -> tuple[str, ...]:
    """The active features at an obstacle of ``kind``: the kind's own, then the global ones it reads."""
    return kind_features(domain.active, kind)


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
        joint: np.ndarray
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


def context_keys(codes: np.ndarray, cardinality: Sequence[int]) -> np.ndarray:
    """Mixed-radix integer per row of codes (-1 = unknown gets its own digit): one key per context."""
    key = np.zeros(codes.shape[0], dtype=np.int64)
    for j, card in enumerate(cardinality):
        key = key * (card + 1) + (codes[:, j].astype(np.int64) + 1)
    return key


def cell_keys(table: FeedbackTable, columns: Sequence[str], rows: np.ndarray | None = None) -> np.ndarray:
    """:func:`context_keys` of the table's ``rows`` (every row if None) over ``columns`` (taken in the table's
    column order): one key per row's cell."""
    idx = table.column_indices(_ordered(table.columns, columns))
    codes = table.codes if rows is None else table.codes[rows]
    return context_keys(codes[:, idx], [table.cardinality[i] for i in idx])


def loo_correct(
    table: FeedbackTable, rows: np.ndarray, candidates: Sequence[Candidate], features: Sequence[str]
) -> np.ndarray:
    """Per candidate and selected row, whether the row's answer is predicted right with the row held out.

    The rows are grouped into cells by their values of ``features`` (the active features), of the
    candidate and their level; every row is predicted by the majority answer of the OTHER rows of its cell.
    Where those are tied or there are none, it backs off to the other rows of its cell without the
    candidate (the active context and level), and to yes where those tie too (as a counts profile's
    P(yes) >= 0.5 does). So a candidate is judged where its refinement has data: a finer partition is
    not blamed for the default answer of a cell emptied by holding its only row out, which made a
    candidate with fewer values look better on sparse contexts whatever the answers said. Shape
    ``(len(candidates), len(rows))``.
    """
    rows = np.asarray(rows, dtype=np.int64)
    out = np.zeros((len(candidates), rows.size), dtype=bool)
    if rows.size == 0:
        return out
    yes = table.yes[rows]
    level = table.level[rows].astype(np.int64)

    def others(columns: Sequence[str]) -> np.ndarray:
        """Per row: yes minus no answers among the other rows of its cell over ``columns`` and level."""
        keys = cell_keys(table, columns, rows) * 3 + level
        _, inverse = np.unique(keys, return_inverse=True)
        n_yes = np.bincount(inverse, weights=yes.astype(float))
        n_all = np.bincount(inverse).astype(float)
        return 2.0 * (n_yes[inverse] - yes) - (n_all[inverse] - 1.0)

    parent = others(features)
    for c, names in enumerate(candidates):
        margin = others((*features, *names))
        margin = np.where(margin == 0.0, parent, margin)
        out[c] = (margin >= 0.0) == yes
    return out


def loo_accuracy(
    table: FeedbackTable, rows: np.ndarray, candidates: Sequence[Candidate], features: Sequence[str]
) -> np.ndarray:
    """How well each candidate, given ``features``, predicts the answers of the selected rows, each held out
    (:func:`loo_correct`): the share of rows predicted right, a leave-one-out accuracy, so a candidate gains
    nothing by isolating single noisy rows, as a finer partition would on the discrimination score. No
    rows gives 0."""
    right = loo_correct(table, rows, candidates, features)
    return right.mean(axis=1) if right.shape[1] else np.zeros(len(candidates))


def rank_candidates(
    candidates: Sequence[Candidate],
    scores: np.ndarray,
    *,
    explains: ties.Key | None = None,
    values: Sequence[int] | None = None,
    priority: Sequence[float] | np.ndarray | None = None,
) -> list[tuple[Candidate, float]]:
    """Candidates with their scores, best first (the rule of :mod:`multicas.discovery.ties`).

    Args:
        candidates, scores: the candidates and their discrimination scores on the sampled context.
        explains: per candidate (or computed for a tied group), how well it explains the action's other
            contexts, e.g. :func:`loo_accuracy` on the action's training rows.
        values: per candidate, its number of values (fewer is preferred on ties).
        priority: per candidate, the pass's seeded draw (:func:`multicas.discovery.ties.priorities`).

    Keys that are not given are skipped; candidates tied on every given key are listed by their sorted
    feature names.
    """
    keys: list[ties.Key] = [np.asarray(scores, dtype=float)]
    if explains is not None:
        keys.append(explains)
    if values is not None:
        keys.append(-np.asarray(values, dtype=float))
    if priority is not None:
        keys.append(np.asarray(priority, dtype=float))
    order = ties.rank(candidates, keys)
    return [(tuple(candidates[i]), float(scores[i])) for i in order]
