"""Tests of the leave-one-out accuracy that breaks ties between equally scored candidates."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from multicas.discovery import loo_accuracy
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
    # x = 0 holds yes, yes, no: each yes is predicted by (yes, no), a tie, so yes (right); the no by (yes, yes):
    # wrong. x = 1 holds no, no: both right. z = 0 holds yes, no: each predicted by the other, both wrong;
    # z = 1 holds yes, no, no: the yes by (no, no) wrong, each no by (yes, no) -> yes, wrong. (x, z): (0, 0)
    # holds yes, no: both wrong; (0, 1) holds one yes, alone, so predicted yes: right; (1, 1): both right.
    np.testing.assert_allclose(acc, [4 / 5, 0.0, 3 / 5])


def test_cells_are_split_by_the_active_context_and_the_level() -> None:
    # x explains region 0; region 1 answers no at level 1 and yes at level 2 whatever x.
    rows = [(0, 0, 0)] * 3 + [(0, 1, 0)] * 3 + [(1, 0, 0), (1, 1, 0)] * 2
    level = [1] * 6 + [1, 1, 2, 2]
    yes = [True] * 3 + [False] * 3 + [False, False, True, True]
    t = table(rows, level, yes)
    # Region 0: six rows right. Region 1's cells (x by level) hold one row each, predicted yes from an empty
    # cell: the two level-2 yeses are right, the level-1 noes wrong. Pooling the levels would pair each no
    # with a yes and get all four wrong (6 / 10).
    assert loo_accuracy(t, np.arange(len(rows)), [("x",)], ("r",))[0] == pytest.approx(8 / 10)
    assert loo_accuracy(t, np.arange(6), [("x",), ("z",)], ("r",)).tolist() == [1.0, 0.0]
    assert loo_accuracy(t, np.arange(0), [("x",)], ("r",)).tolist() == [0.0]
