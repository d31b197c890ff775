"""Order-free ranking of candidate discriminators: how Algorithm 1 breaks ties.

Where two candidates explain the sampled state's context equally well, the paper's argmax (of the
discrimination score in step 3, of the validation accuracy in step 5) is not defined. A feature that maps
one-to-one onto another in that context (a door colour that matches the door size in one building) has
the same score and the same validation accuracy there, so any fixed order (the campus's declaration order,
a dict's insertion order) would decide which one is added. Here ties are decided by evidence instead:

1. the primary key of the decision (the discrimination score, or the validation accuracy), higher first;
2. how well the candidate *also explains the action's other contexts*, given the active features, higher
   first: in step 3 its leave-one-out accuracy on all of the action's training rows
   (:func:`multicas.discovery.scoring.loo_accuracy`); in step 5 its accuracy on all of the action's
   validation rows, then that leave-one-out accuracy. A proxy that matches the cause in the sampled
   context but not elsewhere loses here;
3. fewer values: the product of the cardinalities of the candidate's features, smaller first;
4. a seeded draw (:func:`draw`): one random order of all of a pass's candidates, drawn once per pass from
   the pass's generator over the candidates listed in canonical order (by their sorted feature names) and
   shared by every decision of the pass. The same seed gives the same choice, whatever the order in which
   the candidates were declared or listed.

Two values of a float key are equal when they differ by at most :data:`TIE_TOLERANCE`. Tied values are
grouped from the top: a group holds every value within the tolerance of its largest one, so the groups
depend on the values only.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from multicas.discovery.types import Candidate

#: Two scores or accuracies closer than this are a tie (they differ by floating-point summation order).
TIE_TOLERANCE = 1e-9

#: A ranking key: one value per candidate (higher is better), or a function computing the values of the
#: candidates at the given indices (called only for groups that are still tied).
Key = np.ndarray | Sequence[float] | Callable[[np.ndarray], np.ndarray]


def canonical(candidate: Candidate) -> tuple[str, ...]:
    """The candidate's feature names sorted: a name for it that no declaration order changes."""
    return tuple(sorted(candidate))


def draw(candidates: Sequence[Candidate], rng: np.random.Generator) -> dict[tuple[str, ...], float]:
    """The pass's seeded draw: a random priority (higher first) per candidate, keyed by :func:`canonical`."""
    names = sorted({canonical(c) for c in candidates})
    perm = rng.permutation(len(names))
    return {name: -float(perm[i]) for i, name in enumerate(names)}


def priorities(candidates: Sequence[Candidate], drawn: Mapping[tuple[str, ...], float]) -> np.ndarray:
    """The drawn priority of each candidate (a key for :func:`rank`); 0 for a candidate not drawn."""
    return np.array([drawn.get(canonical(c), 0.0) for c in candidates], dtype=float)


def _values(key: Key, group: np.ndarray) -> np.ndarray:
    if callable(key):
        return np.asarray(key(group), dtype=float)
    return np.asarray(key, dtype=float)[group]


def _split(group: np.ndarray, values: np.ndarray, tolerance: float) -> list[np.ndarray]:
    """``group`` cut into runs of tied values, best first (each run within ``tolerance`` of its top)."""
    order = np.argsort(-values, kind="stable")
    out: list[np.ndarray] = []
    start = 0
    while start < len(order):
        top = values[order[start]]
        end = start + 1
        while end < len(order) and values[order[end]] >= top - tolerance:
            end += 1
        out.append(group[order[start:end]])
        start = end
    return out


def rank(names: Sequence[Candidate], keys: Sequence[Key], tolerance: float = TIE_TOLERANCE) -> list[int]:
    """Indices into ``names``, best first: lexicographic on ``keys``, each higher-is-better with ties
    within ``tolerance``. Candidates tied on every key (give :func:`priorities` as the last key to leave
    none) are listed in canonical order."""
    groups = [np.arange(len(names))]
    for key in keys:
        refined: list[np.ndarray] = []
        for group in groups:
            refined.extend([group] if len(group) < 2 else _split(group, _values(key, group), tolerance))
        groups = refined
    out: list[int] = []
    for group in groups:
        out.extend(sorted((int(i) for i in group), key=lambda i: canonical(names[i])))
    return out


def n_values(cardinality: Sequence[int], columns: Sequence[str], candidate: Candidate) -> int:
    """The number of values of ``candidate``: the product of its features' cardinalities."""
    return int(np.prod([cardinality[columns.index(f)] for f in candidate], dtype=np.int64))


def to_validate(
    ranked: Sequence[tuple[Candidate, float]], explains: Callable[[Sequence[Candidate]], np.ndarray], k: int
) -> list[tuple[Candidate, float]]:
    """The candidates Algorithm 1's step 4 trains and validates (with a screen: screens first): the top
    ``k`` of ``ranked`` (by discrimination score), then the top ``k`` by ``explains`` (leave-one-out accuracy
    on all of the action's training rows) that are not among them, in the order of ``ranked``.

    On a small context a proxy's score and the cause's differ by noise: a cut at ``k`` by score alone kept
    colour + mechanism (0.359, third) and dropped size + mechanism (0.347, fourth) on the large campus
    (seed 4), and the proxy was accepted. The cause explains the action's other contexts better, so it is
    screened too. Both rankings use training rows only; the validation rows then choose among at most 2k.
    """
    top = list(ranked[:k])
    if len(ranked) <= k:
        return top
    accuracy = explains([d for d, _ in ranked])
    best = np.argsort(-accuracy, kind="stable")[:k]
    return top + [ranked[i] for i in sorted(int(i) for i in best) if ranked[i] not in top]
