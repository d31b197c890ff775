"""A vectorised value-iteration solver for sparse SSPs, with warm start.

Each sweep is one sparse matrix-vector product over all state-action rows. Self-loops are solved in
closed form: an action that stays in ``s`` with probability ``p`` is worth
``(C(s, a) + sum_{s' != s} T(s, a, s') V(s')) / (1 - p)``, which has the same fixed point as the plain
Bellman backup but converges without the geometric tail a "retry until approved" loop causes.
States that cannot reach a goal have infinite value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from multicas.errors import PlanningError
from multicas.ssp import SSP

DEFAULT_TOLERANCE = 1e-10


@dataclass(frozen=True, slots=True)
class Solution:
    """The result of :func:`solve`.

    Attributes:
        values: V(s), shape ``(n_states,)``; ``inf`` where no goal is reachable.
        q_values: Q(s, a), shape ``(n_states, n_actions)``; ``inf`` for disallowed actions.
        policy: greedy action per state, shape ``(n_states,)`` (lowest index on ties).
        iterations: number of sweeps done.
        residual: max |V_k - V_{k-1}| of the last sweep.
    """

    values: np.ndarray
    q_values: np.ndarray
    policy: np.ndarray
    iterations: int
    residual: float


@dataclass(frozen=True, slots=True, eq=False)
class _Prepared:
    off_diagonal: sp.csr_matrix  # transitions without self-loops
    numerator_cost: np.ndarray  # C(s, a), inf where disallowed or a pure self-loop
    inverse_escape: np.ndarray  # 1 / (1 - p_self)
    goal_mask: np.ndarray
    reach: np.ndarray


def _prepare(ssp: SSP) -> _Prepared:
    n_s, n_a = ssp.n_states, ssp.n_actions
    coo = ssp.transitions.tocoo()
    row_state = coo.row // n_a
    on_diag = coo.col == row_state
    p_self = np.bincount(coo.row[on_diag], weights=coo.data[on_diag], minlength=n_s * n_a)
    off = sp.csr_matrix(
        (coo.data[~on_diag], (coo.row[~on_diag], coo.col[~on_diag])), shape=ssp.transitions.shape
    )
    escape = 1.0 - p_self
    allowed = ssp.allowed.ravel() & (escape > 1e-12)
    inverse = 1.0 / np.where(allowed, escape, 1.0)
    cost = np.where(allowed, ssp.costs.ravel(), np.inf)
    goal_mask = np.zeros(n_s, dtype=bool)
    goal_mask[ssp.goals] = True
    return _Prepared(off, cost, inverse, goal_mask, ssp.can_reach_goal())


def solve(
    ssp: SSP,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = 100_000,
    warm_start: np.ndarray | None = None,
) -> Solution:
    """Solve ``ssp`` by value iteration to a max-norm residual below ``tolerance``.

    Args:
        ssp: the problem; not validated here (call :meth:`SSP.validate` once after building it).
        tolerance: stop when no value changes by more than this in one sweep.
        max_iterations: give up after this many sweeps.
        warm_start: initial values (e.g. the previous solution's); zeros by default.

    Raises:
        PlanningError: if the residual is still above ``tolerance`` after ``max_iterations`` sweeps.
    """
    prep = _prepare(ssp)
    n_s, n_a = ssp.n_states, ssp.n_actions
    live = prep.reach & ~prep.goal_mask
    values = np.zeros(n_s) if warm_start is None else np.array(warm_start, dtype=float, copy=True)
    values[~np.isfinite(values)] = 0.0
    values[~prep.reach] = np.inf
    values[prep.goal_mask] = 0.0
    residual = np.inf
    iterations = 0
    q = np.empty(n_s * n_a)
    with np.errstate(invalid="ignore"):
        while iterations < max_iterations:
            iterations += 1
            np.add(prep.numerator_cost, prep.off_diagonal @ values, out=q)
            q *= prep.inverse_escape
            new = q.reshape(n_s, n_a).min(axis=1)
            new_live, old_live = new[live], values[live]
            # Equal values (also inf == inf: a state that falls into a dead end) have not changed.
            delta = np.where(new_live == old_live, 0.0, np.abs(new_live - old_live))
            residual = float(delta.max()) if delta.size else 0.0
            values[live] = new_live
            if residual <= tolerance:
                break
        else:
            raise PlanningError(f"value iteration did not converge in {max_iterations} sweeps (residual {residual:.3g})")
    q_values = (prep.numerator_cost + prep.off_diagonal @ values) * prep.inverse_escape
    q_values = q_values.reshape(n_s, n_a)
    q_values[np.isnan(q_values)] = np.inf
    policy = np.argmin(q_values, axis=1)
    return Solution(values, q_values, policy, iterations, residual)
