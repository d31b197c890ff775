"""Tests of multicas.discovery.scoring: the candidates, the discrimination matrix, and the leave-one-out accuracy
that breaks ties between equally scored candidates."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from discovery_helpers import table_of

from multicas.campus import load_campus
from multicas.discovery import (
    active_features,
    candidate_sets,
    discrimination_scores,
    loo_accuracy,
)
from multicas.domain import build_domain
from multicas.feedback import FeedbackTable


def table(codes: Sequence[tuple[int, ...]], level: Sequence[int], yes: Sequence[bool]) -> FeedbackTable:
    n = len(codes)
    return FeedbackTable(
        action="open",
        columns=("r", "x", "z"),
        cardinality=(2, 2, 2),
        codes=np.array(codes, dtype=np.int16),
        level=np.array(level, dtype=np.int8),
        yes=np.array(yes, dtype=bool),
        robot=np.array(["r"] * n, dtype=object),
        operator=np.array(["o"] * n, dtype=object),
        episode=np.zeros(n, dtype=np.int64),
    )


def test_leave_one_out_accuracy_by_hand() -> None:
    # (r, x, z): every row in region 0, level 1.
    t = table([(0, 0, 0), (0, 0, 1), (0, 0, 0), (0, 1, 1), (0, 1, 1)], [1] * 5, [True, True, False, False, False])
    acc = loo_accuracy(t, np.arange(5), [("x",), ("z",), ("x", "z")], ("r",))
    # A tie or an empty cell backs off to the region (2 yes, 3 no): there the other four rows of a yes row
    # say no (wrong), those of a no row tie, so yes (wrong). x = 0 holds yes, yes, no: each yes is predicted
    # by (yes, no), a tie, so by the region: wrong; the no by (yes, yes): wrong. x = 1 holds no, no: both
    # right. z = 0 holds yes, no: each predicted by the other, both wrong; z = 1 holds yes, no, no: the yes
    # by (no, no) wrong, each no by (yes, no), a tie, so by the region: wrong. (x, z): (0, 0) holds yes, no:
    # both wrong; (0, 1) holds one yes, alone, so the region's no: wrong; (1, 1): both right.
    np.testing.assert_allclose(acc, [2 / 5, 0.0, 2 / 5])


def test_cells_are_split_by_the_active_context_and_the_level() -> None:
    # x explains region 0; region 1 answers no at level 1 and yes at level 2 whatever x.
    rows = [(0, 0, 0)] * 3 + [(0, 1, 0)] * 3 + [(1, 0, 0), (1, 1, 0)] * 2
    level = [1] * 6 + [1, 1, 2, 2]
    yes = [True] * 3 + [False] * 3 + [False, False, True, True]
    t = table(rows, level, yes)
    # Region 0: six rows right. Region 1's cells (x by level) hold one row each, so each backs off to its
    # region and level, whose other row answers the same: all four right. Pooling the levels would pair
    # each no with a yes and get all four wrong (6 / 10).
    assert loo_accuracy(t, np.arange(len(rows)), [("x",)], ("r",))[0] == pytest.approx(1.0)
    assert loo_accuracy(t, np.arange(6), [("x",), ("z",)], ("r",)).tolist() == [1.0, 0.0]
    assert loo_accuracy(t, np.arange(0), [("x",)], ("r",)).tolist() == [0.0]


def test_candidates_are_every_inactive_feature_and_pair_globals_included() -> None:
    campus = load_campus("reference")
    domain = build_domain(campus)
    singles = [d for d in candidate_sets(domain, "door") if len(d) == 1]
    inactive = [f for f in campus.kind_features("door") if f not in active_features(domain, "door")]
    assert [d[0] for d in singles] == inactive
    assert set(campus.global_features) <= set(inactive)
    pairs = [d for d in candidate_sets(domain, "door") if len(d) == 2]
    assert len(pairs) == len(inactive) * (len(inactive) - 1) // 2
    assert candidate_sets(domain, "door", pairs=False) == singles
    for kind in ("door", "crosswalk"):
        for cand in candidate_sets(domain, kind):
            assert not set(cand) & set(active_features(domain, kind))


def test_discrimination_scores_by_hand() -> None:
    # rows (x, z, level, yes) -> signals: approve, disapprove, none, none; "override" is never observed.
    table = table_of(("x", "z"), (2, 2), [(0, 0), (0, 1), (0, 0), (1, 1)], [1, 1, 2, 2], [True, False, True, True])
    scores = discrimination_scores(table, np.arange(4), [("x",), ("z",), ("x", "z")])
    # x = 0 indicator [1,1,1,0]: corr with approve = (1/4 - 3/4*1/4) / (sqrt(3/16) sqrt(3/16)) = 1/3, the
    # same with disapprove, and with none = (1/4 - 3/4*1/2) / (sqrt(3/16) * 1/2) = -1/sqrt(3); the row max is
    # 1/sqrt(3); x = 1 is the complement (same magnitudes). Score = (2/sqrt(3)) / 2.
    # z = 0 indicator [1,0,1,0]: approve (1/4 - 1/8) / (1/2 sqrt(3/16)) = 1/sqrt(3), disapprove -1/sqrt(3),
    # none 0; z = 1 is the complement. Score = 1/sqrt(3).
    # (x, z): values (0,0) = [1,0,1,0] -> 1/sqrt(3); (0,1) = [0,1,0,0] = the disapprove indicator -> 1;
    # (1,1) = [0,0,0,1]: none (1/4 - 1/8) / (sqrt(3/16) 1/2) = 1/sqrt(3). Score = (1 + 2/sqrt(3)) / 3.
    r3 = 1 / math.sqrt(3)
    np.testing.assert_allclose(scores, [r3, r3, (1 + 2 * r3) / 3], rtol=1e-12)


def test_constant_or_empty_candidates_score_zero_without_nan() -> None:
    table = table_of(("x", "z"), (2, 3), [(0, 2)] * 5, [1, 1, 2, 2, 1], [True, False, True, False, True])
    scores = discrimination_scores(table, np.arange(5), [("x",), ("z",), ("x", "z")])
    np.testing.assert_array_equal(scores, [0.0, 0.0, 0.0])
    empty = discrimination_scores(table, np.array([], dtype=np.int64), [("x",)])
    np.testing.assert_array_equal(empty, [0.0])
