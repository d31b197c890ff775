"""A sparse SSP solver: compiled Gauss-Seidel sweeps with exact policy evaluation, warm-started.

Self-loops are solved in closed form: an action that stays in ``s`` with probability ``p`` is worth
``(C(s, a) + sum_{s' != s} T(s, a, s') V(s')) / (1 - p)``, which has the same fixed point as the plain
Bellman backup but converges without the geometric tail a "retry until approved" loop causes.
States that cannot reach a goal have infinite value.

The rows are prepared on a grid (:mod:`multicas.grid`: useful rows only, slot-major, self-loops
divided out).

Two ways to sweep the grid (:data:`SWEEP_METHODS`):

* ``gauss-seidel`` (the default; :mod:`multicas._sweeps`, compiled with numba): in-place sweeps in
  breadth-first order from the goals, and after each sweep the exact value of the greedy policy it found
  (modified policy iteration; each strongly connected component of the policy graph solved once its exits
  are known). A campus plan is a hundred states long and passes through loops of stochastic states (retry
  at a door, wait at a crosswalk): synchronous sweeps need a path's length of sweeps to move values from
  the goal to the start and then a geometric tail through the loops, about 90 sweeps on the large
  campus; this needs about 6. It starts from the exact values of a proper policy (never from an
  underestimate, which climbs by a loop's cost per sweep), so every later value is an upper bound.
* ``jacobi``: synchronous numpy sweeps (one sparse product per sweep), kept as the reference: every kept
  row is computed with exactly the operations of a full sweep over every row, so its values, sweep
  counts and Q equal those of a plain value iteration bit for bit (tested).

Both stop when no value changes by more than the tolerance in one sweep, and reach the same fixed point
(to the tolerance); ties between equally good actions may be broken differently.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from multicas.errors import PlanningError
from multicas.grid import PreparedSSP, prepare
from multicas.ssp import SSP, policy_values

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


def _matvec_into(grid: sp.csr_matrix) -> Callable[[np.ndarray, np.ndarray], None]:
    """``f(x, out)`` that writes ``grid @ x`` into ``out``, with the very operations of ``grid @ x``.

    scipy's ``csr @ vector`` zero-fills a new vector and calls its ``csr_matvec`` kernel; calling the
    kernel on a reused buffer saves the allocation and the dispatch (a third of a sweep on campus
    sizes). The kernel is private to scipy, so it is checked once against ``@`` and ``@`` is used if
    it is missing or differs.
    """
    if _CSR_MATVEC is None:

        def product(x: np.ndarray, out: np.ndarray) -> None:
            out[:] = grid @ x

        return product
    n_rows, n_cols = grid.shape
    indptr, indices, data = grid.indptr, grid.indices, grid.data

    def kernel(x: np.ndarray, out: np.ndarray) -> None:
        out.fill(0.0)
        _CSR_MATVEC(n_rows, n_cols, indptr, indices, data, x, out)

    return kernel


def _load_csr_matvec() -> Callable[..., None] | None:
    try:
        from scipy.sparse._sparsetools import csr_matvec  # private to scipy: checked below
    except ImportError:
        return None
    probe = sp.csr_matrix(np.array([[0.5, 0.0, 0.25], [0.0, 0.0, 0.0], [0.125, 1.0, 0.0]]))
    x = np.array([1.0, np.inf, 3.0])
    out = np.zeros(3)
    try:
        csr_matvec(3, 3, probe.indptr, probe.indices, probe.data, x, out)
    except (TypeError, ValueError):
        return None
    return csr_matvec if np.array_equal(out, probe @ x) else None


_CSR_MATVEC = _load_csr_matvec()


#: Placeholders for :func:`multicas._sweeps.q_table` when a grid has no twin rows.
_NO_TWINS = np.zeros(0, dtype=bool)
_NO_BLOCKS = np.zeros(0, dtype=np.int64)
_NO_INVERSE = np.zeros(0)

#: How :func:`solve_prepared` sweeps: ``gauss-seidel`` (compiled, in place, breadth first from the goals;
#: the default) or ``jacobi`` (synchronous numpy sweeps, the reference the compiled one is checked against).
SWEEP_METHODS: tuple[str, ...] = ("gauss-seidel", "jacobi")


def solve_prepared(
    prep: PreparedSSP,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = 100_000,
    warm_start: np.ndarray | None = None,
    method: str = "gauss-seidel",
) -> Solution:
    """Value iteration on a prepared SSP; see :func:`solve` for the arguments and errors."""
    if method not in SWEEP_METHODS:
        raise PlanningError(f"unknown sweep method {method!r} (allowed: {', '.join(SWEEP_METHODS)})")
    n_s = prep.n_states
    if method == "jacobi":
        values = np.zeros(n_s) if warm_start is None else np.array(warm_start, dtype=float, copy=True)
        values[~np.isfinite(values)] = 0.0
        values[prep.dead()] = np.inf
        values[prep.goals] = 0.0
        values, iterations, residual = _jacobi(prep, values, tolerance, max_iterations)
    else:  # a non-finite entry is no start there (see _policy_iteration)
        values = np.full(n_s, np.inf) if warm_start is None else np.array(warm_start, dtype=float, copy=True)
        iterations, residual = _policy_iteration(prep, values, tolerance, max_iterations)
    from multicas._sweeps import q_table, read_only

    twins, last_position, last_inverse = prep.twins, prep.last_position, prep.last_inverse
    if twins is None or last_position is None or last_inverse is None:
        twins, last_position, last_inverse = _NO_TWINS, _NO_BLOCKS, _NO_INVERSE
    grid = prep.grid
    q_values, policy = q_table(
        read_only(grid.indptr),
        read_only(grid.indices),
        read_only(grid.data),
        read_only(prep.grid_cost),
        values,
        n_s,
        prep.n_actions,
        read_only(prep.kept_rows),
        read_only(prep.kept_positions),
        prep.block,
        read_only(twins),
        np.array(last_position, dtype=np.int64),  # one compiled version whatever the grid's index type
        read_only(last_inverse),
        read_only(prep.costs),
    )
    q_values = q_values.reshape(n_s, prep.n_actions)
    return Solution(values, q_values, policy, iterations, residual)


#: Exact policy evaluations per solve at most; the sweeps alone then finish (they always converge).
MAX_EVALUATIONS = 200


def _policy_iteration(
    prep: PreparedSSP, values: np.ndarray, tolerance: float, max_iterations: int
) -> tuple[int, float]:
    """Gauss-Seidel sweeps with exact policy evaluation (modified policy iteration), ``values`` in place.

    ``values`` holds the start (a warm start; a non-finite entry means none). The states
    :func:`~multicas._sweeps.sweep_setup` finds infinite get inf and the goals 0; a finite state without a
    finite start starts from the exact value of the setup's proper policy (0 where that is not computed:
    a component too large). After every sweep that has not converged and found a policy not yet
    evaluated, that policy is evaluated exactly (:func:`~multicas._components.evaluate`, at most
    :data:`MAX_EVALUATIONS` times). Returns (sweeps, last residual).

    Raises:
        PlanningError: if a sweep still changes a value by more than ``tolerance`` after ``max_iterations``.
    """
    from multicas._components import evaluate  # numba: imported (and compiled) on first use
    from multicas._sweeps import read_only, sweep, sweep_setup

    n_s, n_slots, goals = prep.n_states, prep.n_slots, prep.goals
    indptr, indices = read_only(prep.grid.indptr), read_only(prep.grid.indices)
    data, cost = read_only(prep.grid.data), read_only(prep.grid_cost)
    # The setup finds every infinite state itself (a superset of PreparedSSP.dead, which is never computed here).
    order, finite, first_policy = sweep_setup(indptr, indices, cost, n_s, n_slots, read_only(goals))
    fixed = np.ones(n_s, dtype=bool)
    fixed[order] = False
    values[~finite] = np.inf
    values[goals] = 0.0
    missing = ~np.isfinite(values[order])
    evaluated = np.full(n_s, -2, dtype=np.int64)
    if missing.any():
        start = values.copy()
        evaluate(indptr, indices, data, cost, order, fixed, first_policy, start)
        unset = order[missing]
        values[unset] = np.where(np.isfinite(start[unset]), start[unset], 0.0)
        evaluated = first_policy
    policy = np.full(n_s, -1, dtype=np.int64)
    evaluations = 0
    residual = math.inf
    for iteration in range(1, max_iterations + 1):
        residual = sweep(indptr, indices, data, cost, n_s, n_slots, order, values, policy)
        if residual <= tolerance:
            return iteration, residual
        if evaluations < MAX_EVALUATIONS and not np.array_equal(policy, evaluated):
            evaluate(indptr, indices, data, cost, order, fixed, policy, values)
            evaluated = policy.copy()
            evaluations += 1
    raise PlanningError(f"value iteration did not converge in {max_iterations} sweeps (residual {residual:.3g})")


def _jacobi(
    prep: PreparedSSP, values: np.ndarray, tolerance: float, max_iterations: int
) -> tuple[np.ndarray, int, float]:
    """Synchronous sweeps (every state from the previous sweep's values): (values, sweeps, residual)."""
    n_s, n_slots = prep.n_states, prep.n_slots
    grid_cost, dead, goals = prep.grid_cost, prep.dead(), prep.goals
    product = _matvec_into(prep.grid)
    q = np.empty(n_slots * n_s)
    slots = q.reshape(n_slots, n_s)
    new = np.empty(n_s)
    change = np.empty(n_s)
    residual = np.inf
    iterations = 0
    with np.errstate(invalid="ignore"):
        while iterations < max_iterations:
            iterations += 1
            product(values, q)
            q += grid_cost
            np.minimum.reduce(slots, axis=0, out=new)
            if dead.size:
                new[dead] = np.inf
            new[goals] = 0.0
            # inf - inf (a state that stays in a dead end) is NaN, which fmax skips: it has not changed.
            np.subtract(new, values, out=change)
            np.abs(change, out=change)
            residual = float(np.fmax.reduce(change)) if n_s else 0.0
            if math.isnan(residual):
                residual = 0.0
            values, new = new, values
            if residual <= tolerance:
                return values, iterations, residual
    raise PlanningError(f"value iteration did not converge in {max_iterations} sweeps (residual {residual:.3g})")


def solve(
    ssp: SSP,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = 100_000,
    warm_start: np.ndarray | None = None,
    method: str = "gauss-seidel",
) -> Solution:
    """Solve ``ssp`` by value iteration to a max-norm residual below ``tolerance``.

    Args:
        ssp: the problem; not validated here (call :meth:`SSP.validate` once after building it).
        tolerance: stop when no value changes by more than this in one sweep.
        max_iterations: give up after this many sweeps.
        warm_start: initial values (e.g. the previous solution's); zeros by default.
        method: one of :data:`SWEEP_METHODS`.

    Raises:
        PlanningError: if the residual is still above ``tolerance`` after ``max_iterations`` sweeps.
    """
    return solve_prepared(
        prepare(ssp), tolerance=tolerance, max_iterations=max_iterations, warm_start=warm_start, method=method
    )


def warm_up() -> None:
    """Compile (or load from numba's cache) every compiled kernel (the solver's, the exact policy values',
    the Q and the parts of given rows, on a three-state SSP; the operator types' EM loop, on two operators).

    The first solve in a fresh environment compiles for about 10 s; a process that must answer in time
    from its first step (a robot's agent process) calls this before it reports ready, and ``multicas
    launch`` calls it once before starting them, so that they all load the cache instead of compiling at
    once. The dtypes are those of every CAS grid of campus size (int32 indices, int64 states).
    """
    t = np.zeros((3, 2, 3))
    t[0, :, 0] = 1.0
    t[1, 0, 0] = 0.5
    t[1, 0, 2] = 0.5
    t[1, 1, 0] = 1.0
    t[2, :, 1] = 1.0
    ssp = SSP(sp.csr_matrix(t.reshape(6, 3)), np.array([[0.0, 0.0], [1.0, 3.0], [1.0, 1.0]]), np.array([0]), 2)
    solution = solve(ssp)
    policy_values(ssp, solution.policy)
    from multicas._sweeps import read_only, row_parts, row_q

    matrix, costs, values = ssp.transitions, ssp.costs.ravel(), solution.values
    ro = read_only
    row_q(ro(matrix.indptr), ro(matrix.indices), ro(matrix.data), ro(costs), ro(values), np.arange(6), 2)
    row_parts(ro(matrix.indptr), ro(matrix.indices), ro(matrix.data), ro(values), np.arange(6), np.arange(6) // 2)
    from multicas.mixture import fit_mixture

    fit_mixture(np.array([[2.0, 1.0], [1.0, 2.0]]), np.array([[2.0, 0.0], [0.0, 1.0]]), 2, np.array([0.5, 0.5]))
