"""How consistent each operator is, and how much the operators agree: estimates from the feedback records.

Learning side: only the records (who answered what, in which sensed situation) are read, never an
operator's rules or noise. A *context* is one obstacle action, the complete sensed feature values of the
record and its level, so that an operator who follows a rule answers every record of a context alike but
for noise.

* ``noise_estimate``: the share of an operator's answers that contradict its own consensus in a context:
  over the contexts where it answered at least twice, the minority answers (half of them on a tie) over
  all its answers there. An operator whose answers are a coin flip with probability ``noise`` contradicts
  itself about ``noise / 2`` of the time (less in small contexts), whatever its rule.
* ``agreement``: Krippendorff's alpha for nominal data, computed over the pairs of answers given by
  *different* operators in the same context (this operator and any other): ``1 - D_o / D_e``, with ``D_o``
  the share of such pairs that disagree and ``D_e`` the disagreement expected by chance from the answers
  pooled over those contexts (``2 Y (T - Y) / (T (T - 1))`` for ``T`` answers, ``Y`` of them yes). 1 =
  always agrees with the others, 0 = no better than chance, below 0 = systematic disagreement. The pool's
  alpha uses every cross-operator pair.
* ``type``: with the mixture model, each operator's most likely latent type (:func:`multicas.mixture.
  select_types` on the contexts above, all actions together) and its membership probability.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from multicas.campus import Campus
from multicas.feedback import KIND_OF_ACTION, FeedbackLog, FeedbackRecord
from multicas.mixture import cell_counts, select_types
from multicas.operator_models import context_cells

#: The columns of ``operators.csv``.
CONSISTENCY_COLUMNS = (
    "operator",
    "answered",
    "noise_estimate",
    "agreement",
    "shared_contexts",
    "type",
    "type_membership",
)


def _counts(log: FeedbackLog) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """The operators, and per record: its operator index, context index and answer."""
    operators: list[np.ndarray] = []
    cells: list[np.ndarray] = []
    yes: list[np.ndarray] = []
    offset = 0
    for action in KIND_OF_ACTION:
        table = log.table(action)
        if len(table) == 0:
            continue
        keys = context_cells(table.codes, table.level, table.cardinality)
        _, inverse = np.unique(keys, return_inverse=True)
        cells.append(inverse + offset)
        offset += int(inverse.max()) + 1
        operators.append(np.asarray(table.operator, dtype=str))
        yes.append(table.yes)
    if not cells:
        return [], np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
    names, op_index = np.unique(np.concatenate(operators), return_inverse=True)
    return [str(n) for n in names], op_index, np.concatenate(cells), np.concatenate(yes)


def _alpha(n: np.ndarray, y: np.ndarray, rows: np.ndarray) -> tuple[float, int]:
    """Krippendorff's alpha over cross-operator pairs involving the operators ``rows`` (see the module docstring),
    and the number of contexts it is computed on."""
    total_n, total_y = n.sum(axis=0), y.sum(axis=0)
    mine_n, mine_y = n[rows], y[rows]
    other_n, other_y = total_n - mine_n, total_y - mine_y
    shared = (mine_n > 0) & (other_n > 0)
    pairs = (mine_n * other_n)[shared].sum()
    disagree = (mine_y * (other_n - other_y) + (mine_n - mine_y) * other_y)[shared].sum()
    units = shared.any(axis=0)
    t, t_yes = total_n[units].sum(), total_y[units].sum()
    if pairs == 0 or t < 2:
        return math.nan, int(units.sum())
    expected = 2.0 * t_yes * (t - t_yes) / (t * (t - 1.0))
    if expected == 0:
        return (1.0 if disagree == 0 else math.nan), int(units.sum())
    return float(1.0 - (disagree / pairs) / expected), int(units.sum())


def pool_alpha(n: np.ndarray, y: np.ndarray) -> float:
    """Krippendorff's alpha of the whole pool: every pair of answers by different operators in a context."""
    pairs = disagree = 0.0
    for o in range(n.shape[0]):
        others_n, others_y = n.sum(axis=0) - n[o], y.sum(axis=0) - y[o]
        pairs += float((n[o] * others_n).sum())
        disagree += float((y[o] * (others_n - others_y) + (n[o] - y[o]) * others_y).sum())
    shared = ((n > 0).sum(axis=0) >= 2) if n.size else np.zeros(0, dtype=bool)
    t, t_yes = n.sum(axis=0)[shared].sum(), y.sum(axis=0)[shared].sum()
    if pairs == 0 or t < 2:
        return math.nan
    expected = 2.0 * t_yes * (t - t_yes) / (t * (t - 1.0))
    return float(1.0 - (disagree / pairs) / expected) if expected > 0 else math.nan


def operator_consistency(
    campus: Campus, records: Sequence[FeedbackRecord], with_types: bool
) -> tuple[list[dict[str, object]], float]:
    """The ``operators.csv`` rows (see the module docstring) and the pool's alpha."""
    log = FeedbackLog(campus)
    log.extend(records)
    names, operator, cell, yes = _counts(log)
    if not names:
        return [], math.nan
    n_cells = int(cell.max()) + 1
    n, y = cell_counts(operator, cell, yes, len(names), n_cells)
    labels: list[str] = [""] * len(names)
    membership = [math.nan] * len(names)
    if with_types:
        mix = select_types(operator, cell, yes, len(names), n_cells)
        labels = [f"t{int(t)}" for t in mix.labels()]
        membership = [float(m) for m in mix.membership.max(axis=1)]
    rows = []
    for o, name in enumerate(names):
        repeated = n[o] >= 2
        answered_repeated = n[o][repeated].sum()
        minority = np.minimum(y[o], n[o] - y[o])[repeated].sum()
        alpha, shared = _alpha(n, y, np.array([o]))
        rows.append(
            {
                "operator": name,
                "answered": int(n[o].sum()),
                "noise_estimate": float(minority / answered_repeated) if answered_repeated else math.nan,
                "agreement": alpha,
                "shared_contexts": shared,
                "type": labels[o],
                "type_membership": membership[o],
            }
        )
    return rows, pool_alpha(n, y)


def _show(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.3f}"


def format_consistency(rows: Sequence[dict[str, object]], alpha: float) -> str:
    """The operators' consistency as a plain-text table (for ``summary.md``)."""
    lines = [f"{'operator':<16} {'answered':>9} {'noise est.':>11} {'agreement':>10} {'shared':>7}  type"]
    for r in rows:
        noise, agree = (_show(float(str(r[key]))) for key in ("noise_estimate", "agreement"))
        lines.append(
            f"{r['operator']!s:<16} {r['answered']!s:>9} {noise:>11} {agree:>10} "
            f"{r['shared_contexts']!s:>7}  {r['type'] or '-'}"
        )
    lines.append(f"pool agreement (Krippendorff's alpha, cross-operator pairs): {alpha:.3f}")
    return "\n".join(lines)
