"""The straightforward implementations the fast code is checked against, bit for bit.

* :func:`reference_build`: Eq. (1) of the augmented SSP straight from COO pieces (no cached pattern);
* :func:`reference_solve`: value iteration over every row of an SSP (no grid, no twin rows), with the
  self-loop closed form of :mod:`multicas.planning`.

Shared by the planner's and the CAS's tests, so both compare against one reference.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from multicas.autonomy import CostModel
from multicas.cas import N_CAS_ACTIONS, Plan, plan
from multicas.domain import DomainModel
from multicas.errors import PlanningError
from multicas.ssp import SSP
from multicas.types import N_ACTIONS, N_LEVELS


def reference_build(domain: DomainModel, feedback: np.ndarray, costs: CostModel = CostModel()) -> tuple:
    """Eq. (1) straight from COO pieces: (matrix, costs) of the augmented SSP."""
    n = domain.n_states
    t, h = domain.transitions.tocoo(), domain.human_transitions.tocoo()
    approve, no_override = feedback[..., 0].ravel(), feedback[..., 1].ravel()
    sa = np.arange(n * N_ACTIONS)
    rows = np.concatenate([h.row * 4, t.row * 4 + 1, sa * 4 + 1, t.row * 4 + 2, h.row * 4 + 2, t.row * 4 + 3])
    cols = np.concatenate([h.col, t.col, sa // N_ACTIONS, t.col, h.col, t.col])
    data = np.concatenate(
        [
            h.data,
            approve[t.row] * t.data,
            1.0 - approve,
            no_override[t.row] * t.data,
            (1.0 - no_override[h.row]) * h.data,
            t.data,
        ]
    )
    keep = data > 0
    matrix = sp.csr_matrix((data[keep], (rows[keep], cols[keep])), shape=(n * N_CAS_ACTIONS, n))
    level_cost = np.asarray(costs.human_cost) + np.asarray(costs.autonomy_cost)
    cost = np.broadcast_to(domain.costs[:, :, None] + level_cost, (n, N_ACTIONS, N_LEVELS)).copy()
    cost[:, :, 2] += costs.override_cost * (1.0 - feedback[..., 1])
    return matrix, cost.reshape(n, N_CAS_ACTIONS)


def reference_solve(ssp: SSP, warm_start: np.ndarray | None = None, max_iterations: int = 100_000) -> tuple:
    """Value iteration over every row: (values, Q, policy, sweeps, residual).

    Raises:
        PlanningError: if the residual is still above 1e-10 after ``max_iterations`` sweeps.
    """
    n_s, n_a = ssp.n_states, ssp.n_actions
    coo = ssp.transitions.tocoo()
    on_diag = coo.col == coo.row // n_a
    p_self = np.bincount(coo.row[on_diag], weights=coo.data[on_diag], minlength=n_s * n_a)
    escape = 1.0 - p_self
    allowed = ssp.allowed.ravel() & (escape > 1e-12)
    inverse = 1.0 / np.where(allowed, escape, 1.0)
    cost = np.where(allowed, ssp.costs.ravel() * inverse, np.inf)
    keep = ~on_diag & allowed[coo.row] & (coo.data != 0)
    off = sp.csr_matrix((coo.data[keep] * inverse[coo.row[keep]], (coo.row[keep], coo.col[keep])), shape=coo.shape)
    dead = ~ssp.can_reach_goal()
    values = np.zeros(n_s) if warm_start is None else np.array(warm_start, dtype=float)
    values[~np.isfinite(values)] = 0.0
    values[dead] = np.inf
    values[ssp.goals] = 0.0
    sweeps, residual = 0, np.inf
    with np.errstate(invalid="ignore"):
        while residual > 1e-10:
            if sweeps == max_iterations:
                raise PlanningError("did not converge")
            sweeps += 1
            new = (off @ values + cost).reshape(n_s, n_a).min(axis=1)
            new[dead] = np.inf
            new[ssp.goals] = 0.0
            residual = float(np.fmax.reduce(np.abs(new - values)))
            residual = 0.0 if np.isnan(residual) else residual
            values = new
        q = (off @ values + cost).reshape(n_s, n_a)
    q[np.isnan(q)] = np.inf
    return values, q, np.argmin(q, axis=1), sweeps, residual


def assert_same_plan(result: object, reference: tuple) -> None:
    """``result`` (a :class:`multicas.cas.Plan`) equals ``reference`` (from :func:`reference_solve`) bit for bit."""
    values, q, policy, sweeps, residual = reference
    assert isinstance(result, Plan)
    np.testing.assert_array_equal(result.values, values)
    np.testing.assert_array_equal(result.solution.q_values, q)
    np.testing.assert_array_equal(result.solution.policy, policy)
    np.testing.assert_array_equal(result.action * N_LEVELS + result.level, policy)
    assert (result.solution.iterations, result.solution.residual) == (sweeps, residual)


def assert_equivalent_plan(result: object, reference: tuple, tolerance: float = 1e-7) -> None:
    """``result`` reaches ``reference``'s fixed point: the same infinite values, values and Q within
    ``tolerance``, and a policy that is greedy for the reference's Q (up to ``tolerance``). Sweep counts
    differ by design (Gauss-Seidel with exact policy evaluation against synchronous sweeps)."""
    values, q, _policy, _sweeps, _residual = reference
    assert isinstance(result, Plan)
    np.testing.assert_array_equal(np.isfinite(result.values), np.isfinite(values))
    np.testing.assert_allclose(result.values, values, rtol=0, atol=tolerance)
    np.testing.assert_array_equal(np.isfinite(result.solution.q_values), np.isfinite(q))
    np.testing.assert_allclose(result.solution.q_values, q, rtol=0, atol=tolerance)
    n = len(values)
    chosen = q[np.arange(n), result.solution.policy]
    best = q.min(axis=1)
    assert np.all((chosen <= best + tolerance) | ~np.isfinite(best))
    np.testing.assert_array_equal(result.action * N_LEVELS + result.level, result.solution.policy)


def assert_plans_match(model: SSP, reference_ssp: SSP, warm_start: np.ndarray | None = None) -> None:
    """Plan ``model`` both ways against :func:`reference_solve` on ``reference_ssp``: the synchronous
    (``jacobi``) sweeps equal it bit for bit, the default solver reaches the same fixed point."""
    reference = reference_solve(reference_ssp, warm_start)
    assert_same_plan(plan(model, warm_start=warm_start, method="jacobi"), reference)
    assert_equivalent_plan(plan(model, warm_start=warm_start), reference)


def reference_level_q(ssp: SSP, values: np.ndarray) -> np.ndarray:
    """Q of every row given V, with sparse products (the implementation the compiled one replaced):
    ``(C + sum_{s' != s} T V) / (1 - p_self)``, inf for a row that never leaves or may reach an inf value."""
    coo = ssp.transitions.tocoo()
    on_diag = coo.col == coo.row // ssp.n_actions
    p_self = np.bincount(coo.row[on_diag], weights=coo.data[on_diag], minlength=coo.shape[0])
    off = sp.csr_matrix((coo.data[~on_diag], (coo.row[~on_diag], coo.col[~on_diag])), shape=coo.shape)
    expected = off @ np.where(np.isfinite(values), values, 0.0)
    dead = (off @ (~np.isfinite(values)).astype(float)) > 0
    escape = 1.0 - p_self
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(escape > 1e-12, (ssp.costs.ravel() + expected) / np.where(escape > 1e-12, escape, 1.0), np.inf)
    q[dead] = np.inf
    return q.reshape(ssp.n_states, N_ACTIONS, N_LEVELS)
