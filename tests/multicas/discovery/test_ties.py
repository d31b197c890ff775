"""Tests of the order-free tie-breaking rule (multicas.discovery.ties) and the ranking of step 3."""

from __future__ import annotations

import numpy as np

from multicas.discovery import rank_candidates
from multicas.discovery.ties import TIE_TOLERANCE, canonical, draw, n_values, priorities, rank


def test_rank_is_lexicographic_with_a_tolerance_on_every_key() -> None:
    names = [("a",), ("b",), ("c",), ("d",)]
    first = [0.5, 0.5 + TIE_TOLERANCE / 10, 0.4, 0.5]
    second = [0.1, 0.2, 0.9, 0.3]
    assert rank(names, [first, second]) == [3, 1, 0, 2]  # a, b and d tie on the first key
    assert rank(names, [first]) == [0, 1, 3, 2]  # then canonical (name) order, never position


def test_callable_keys_are_only_asked_about_groups_that_are_still_tied() -> None:
    asked: list[list[int]] = []

    def second(group: np.ndarray) -> np.ndarray:
        asked.append(sorted(int(i) for i in group))
        return np.asarray(group, dtype=float)

    assert rank([("a",), ("b",), ("c",)], [[0.9, 0.5, 0.5], second]) == [0, 2, 1]
    assert asked == [[1, 2]]


def test_the_draw_does_not_depend_on_the_listing_order() -> None:
    listed = [("size",), ("color",), ("size", "color"), ("mechanism",)]
    again = [("color",), ("mechanism",), ("color", "size"), ("size",)]
    for seed in range(10):
        a = draw(listed, np.random.default_rng(seed))
        b = draw(again, np.random.default_rng(seed))
        assert a == b
        np.testing.assert_array_equal(priorities(listed, a)[[0, 1, 2]], priorities(again, b)[[3, 0, 2]])
    chosen = {max(listed, key=lambda c: draw(listed, np.random.default_rng(s))[canonical(c)]) for s in range(20)}
    assert len(chosen) > 1  # a draw, not a fixed preference


def test_ranking_never_follows_the_declaration_order() -> None:
    # Two one-to-one features tie on score, on the leave-one-out accuracy and on values: only the draw decides,
    # and for a given seed it decides the same way whatever the candidates' order.
    cands = [("x",), ("y",), ("z",)]
    scores = np.array([0.7, 0.7, 0.3])
    winners = set()
    for seed in range(12):
        drawn = draw(cands, np.random.default_rng(seed))
        forward = rank_candidates(cands, scores, values=[2, 2, 2], priority=priorities(cands, drawn))
        backward = rank_candidates(cands[::-1], scores[::-1], values=[2, 2, 2], priority=priorities(cands[::-1], drawn))
        assert forward == backward
        assert forward[2][0] == ("z",)
        winners.add(forward[0][0])
    assert winners == {("x",), ("y",)}


def test_fewer_values_and_the_other_contexts_come_before_the_draw() -> None:
    cands = [("color",), ("size",)]
    scores = np.array([0.6, 0.6])
    drawn: dict[tuple[str, ...], float] = {("color",): 0.0, ("size",): -1.0}  # the draw alone would pick colour
    by_values = rank_candidates(cands, scores, values=[4, 3], priority=priorities(cands, drawn))
    assert by_values[0][0] == ("size",)
    by_context = rank_candidates(
        cands, scores, explains=np.array([0.2, 0.5]), values=[4, 4], priority=priorities(cands, drawn)
    )
    assert by_context[0][0] == ("size",)
    assert n_values((2, 3, 4), ("a", "b", "c"), ("a", "c")) == 8


def test_ranking_prefers_fewer_values_on_ties() -> None:
    # A pair has more values than either of its features (the product of their cardinalities).
    ranked = rank_candidates([("a", "b"), ("b",), ("a",)], np.array([0.5, 0.5, 0.2]), values=[6, 2, 3])
    assert [d for d, _ in ranked] == [("b",), ("a", "b"), ("a",)]
