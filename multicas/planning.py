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
    # Rows are ordered action-major (row ``a * n_states + s``) so that the min over actions in a sweep
    # is an element-wise minimum of contiguous blocks, and both parts are already divided by 1 - p_self.
    off_diagonal: sp.csr_matrix  # T(s, a, s') / (1 - p_self) for s' != s; empty rows where disallowed
    cost: np.ndarray  # C(s, a) / (1 - p_self), inf where disallowed or a pure self-loop
    goals: np.ndarray  # goal state numbers (value 0)
    dead: np.ndarray  # state numbers that cannot reach a goal (value inf)


def _prepare(ssp: SSP) -> _Prepared:
    n_s, n_a = ssp.n_states, ssp.n_actions
    coo = ssp.transitions.tocoo()
    on_diag = coo.col == coo.row // n_a
    p_self = np.bincount(coo.row[on_diag], weights=coo.data[on_diag], minlength=n_s * n_a)
    escape = 1.0 - p_self
    allowed = ssp.allowed.ravel() & (escape > 1e-12)
    inverse = 1.0 / np.where(allowed, escape, 1.0)
    cost = np.where(allowed, ssp.costs.ravel() * inverse, np.inf)
    keep = ~on_diag & allowed[coo.row] & (coo.data != 0)
    rows = coo.row[keep]
    off = sp.csr_matrix(
        (coo.data[keep] * inverse[rows], ((rows % n_a) * n_s + rows // n_a, coo.col[keep])),
        shape=ssp.transitions.shape,
    )
    cost = np.ascontiguousarray(cost.reshape(n_s, n_a).T).ravel()
    dead = np.flatnonzero(~ssp.can_reach_goal())
    return _Prepared(off, cost, np.asarray(ssp.goals, dtype=np.int64), dead)


def _q_action_major(prep: _Prepared, values: np.ndarray) -> np.ndarray:
    """Q for every (a, s) in action-major order (inf where disallowed or leading to an inf state)."""
    q = prep.off_diagonal @ values
    q += prep.cost
    return q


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
    values = np.zeros(n_s) if warm_start is None else np.array(warm_start, dtype=float, copy=True)
    values[~np.isfinite(values)] = 0.0
    values[prep.dead] = np.inf
    values[prep.goals] = 0.0
    residual = np.inf
    iterations = 0
    with np.errstate(invalid="ignore"):
        while iterations < max_iterations:
            iterations += 1
            new = _q_action_major(prep, values).reshape(n_a, n_s).min(axis=0)
            new[prep.dead] = np.inf
            new[prep.goals] = 0.0
            # inf - inf (a state that stays in a dead end) is NaN, which fmax skips: it has not changed.
            residual = float(np.fmax.reduce(np.abs(new - values))) if n_s else 0.0
            if np.isnan(residual):
                residual = 0.0
            values = new
            if residual <= tolerance:
                break
        else:
            raise PlanningError(f"value iteration did not converge in {max_iterations} sweeps (residual {residual:.3g})")
        q_values = np.ascontiguousarray(_q_action_major(prep, values).reshape(n_a, n_s).T)
    q_values[np.isnan(q_values)] = np.inf
    policy = np.argmin(q_values, axis=1)
    return Solution(values, q_values, policy, iterations, residual)
