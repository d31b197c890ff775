"""A vectorised value-iteration solver for sparse SSPs, with warm start.

Each sweep is one sparse matrix-vector product over the state-action rows that can matter. Self-loops
are solved in closed form: an action that stays in ``s`` with probability ``p`` is worth
``(C(s, a) + sum_{s' != s} T(s, a, s') V(s')) / (1 - p)``, which has the same fixed point as the plain
Bellman backup but converges without the geometric tail a "retry until approved" loop causes.
States that cannot reach a goal have infinite value.

The solver only carries *useful* rows: a disallowed action or a pure self-loop is worth ``inf`` and is
left out, and a caller may name *twin* rows (an exact copy of another row of the same state with a
cost at least as high, so never strictly better; see :mod:`multicas._cas_fast`), which are left
out of the sweeps and get their Q once at the end. The useful rows are laid out slot-major on a grid
of ``n_slots x n_states`` rows (row ``slot * n_states + s``; slots a state does not use are empty with
cost ``inf``), so the min over a state's rows is an element-wise minimum of contiguous blocks. Every
kept row is computed with exactly the same floating-point operations as a full sweep would, so the
values, sweep counts and Q are the same bit for bit, only cheaper.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from multicas.errors import PlanningError
from multicas.ssp import SSP

DEFAULT_TOLERANCE = 1e-10
#: An action whose probability of leaving its state is at most this is treated as a pure self-loop (inf).
ESCAPE_EPSILON = 1e-12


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
class PreparedSSP:
    """An SSP ready for sweeps (see the module docstring); build it with :func:`prepare_rows`.

    Attributes:
        n_states: number of states.
        n_actions: number of actions.
        grid: ``T(s, a, s') / (1 - p_self)`` for ``s' != s`` of the useful rows, on the slot-major grid.
        grid_cost: ``C(s, a) / (1 - p_self)`` per grid row, ``inf`` on empty slots.
        n_slots: number of grid slots (at least 1).
        kept_rows: the original row numbers (``s * n_actions + a``) on the grid.
        kept_positions: their grid rows.
        block: rows come in blocks of this many consecutive rows; a twin copies the last row of its block.
        twins: boolean per row, the twins left out of the sweeps (None: no twins).
        last_position: per block, the grid row of its last row (-1 if not on the grid).
        last_inverse: per block, ``1 / (1 - p_self)`` of its last row (1 if not on the grid).
        costs: C per row (the twins' Q needs their own cost).
        goals: goal state numbers (value 0).
        dead: state numbers that cannot reach a goal (value inf).
    """

    n_states: int
    n_actions: int
    grid: sp.csr_matrix
    grid_cost: np.ndarray
    n_slots: int
    kept_rows: np.ndarray
    kept_positions: np.ndarray
    block: int
    twins: np.ndarray | None
    last_position: np.ndarray | None
    last_inverse: np.ndarray | None
    costs: np.ndarray
    goals: np.ndarray
    dead: np.ndarray


@dataclass(frozen=True, slots=True, eq=False)
class _GridShape:
    """Where the kept rows and their nonzero entries go on the grid (no probabilities; read-only)."""

    kept_rows: np.ndarray
    entries: np.ndarray  # flat index into ``data`` of every entry of the kept rows, in row order
    nonzero: np.ndarray  # which of them are nonzero (the grid holds only those)
    row_of: np.ndarray  # the kept row (0..) of each nonzero entry
    target: np.ndarray  # its place in the grid's data
    columns: np.ndarray  # the grid's CSR indices
    indptr: np.ndarray  # the grid's CSR row pointers
    n_slots: int
    positions: np.ndarray  # the grid row of each kept row
    last: np.ndarray  # which kept rows are the last row of their block
    last_blocks: np.ndarray  # their blocks
    last_positions: np.ndarray  # per block: the grid row of its last row, -1 if not kept


def _grid_shape(
    n_states: int,
    n_actions: int,
    block: int,
    kept_rows: np.ndarray,
    starts: np.ndarray,
    lengths: np.ndarray,
    columns: np.ndarray,
    stride: int,
    flat: np.ndarray,
) -> _GridShape:
    kept_states = kept_rows // n_actions
    per_state = np.bincount(kept_states, minlength=n_states)
    n_slots = max(int(per_state.max(initial=0)), 1)
    first = np.cumsum(per_state) - per_state
    positions = (np.arange(kept_rows.size) - first[kept_states]) * n_states + kept_states
    # Every entry of the kept rows, grouped by row in kept order; the grid keeps the nonzero ones.
    kept_block, kept_level = np.divmod(kept_rows, block)
    kept_lengths = lengths[kept_block]
    ends = np.cumsum(kept_lengths)
    row_of = np.repeat(np.arange(kept_rows.size), kept_lengths)
    entry = np.arange(row_of.size) + np.repeat(starts[kept_block] - (ends - kept_lengths), kept_lengths)
    entries = kept_level[row_of] * stride + entry
    nonzero = flat[entries] != 0
    row_of = row_of[nonzero]
    # Lay the rows out on the grid (slot-major): each row's entries go, in order, to its grid row.
    counts = np.bincount(row_of, minlength=kept_rows.size)
    grid_lengths = np.zeros(n_slots * n_states, dtype=np.int64)
    grid_lengths[positions] = counts
    indptr = np.zeros(n_slots * n_states + 1, dtype=np.int64)
    np.cumsum(grid_lengths, out=indptr[1:])
    target = (indptr[positions] - (np.cumsum(counts) - counts))[row_of] + np.arange(row_of.size)
    index_type = np.int32 if max(row_of.size, n_states) < np.iinfo(np.int32).max else np.int64
    grid_columns = np.empty(row_of.size, dtype=index_type)
    grid_columns[target] = columns[entry[nonzero]]
    last = kept_level == block - 1
    last_positions = np.full(n_states * n_actions // block, -1, dtype=index_type)
    last_positions[kept_block[last]] = positions[last]
    shape = _GridShape(
        kept_rows=kept_rows,
        entries=entries,
        nonzero=nonzero,
        row_of=row_of,
        target=target,
        columns=grid_columns,
        indptr=indptr.astype(index_type),
        n_slots=n_slots,
        positions=positions,
        last=last,
        last_blocks=kept_block[last],
        last_positions=last_positions,
    )
    for name in (
        "kept_rows",
        "entries",
        "nonzero",
        "row_of",
        "target",
        "columns",
        "indptr",
        "positions",
        "last",
        "last_blocks",
        "last_positions",
    ):
        getattr(shape, name).flags.writeable = False
    return shape


def prepare_rows(
    *,
    n_states: int,
    n_actions: int,
    starts: np.ndarray,
    lengths: np.ndarray,
    columns: np.ndarray,
    data: np.ndarray,
    p_self: np.ndarray | Callable[[np.ndarray], np.ndarray],
    allowed: np.ndarray,
    costs: np.ndarray,
    goals: np.ndarray,
    dead: np.ndarray,
    twins: np.ndarray | None = None,
    cache: dict[str, _GridShape] | None = None,
) -> PreparedSSP:
    """Build the sweep grid from the off-diagonal entries of each row (rows ``s * n_actions + a``).

    Rows come in blocks of ``block = data.shape[0]`` consecutive rows (row ``b * block + k``) that
    share their successors: block ``b``'s off-diagonal successors (``s' != s``) are
    ``columns[starts[b]:starts[b] + lengths[b]]``, in the order a CSR row holds them (sorted), and row
    ``b * block + k`` has the probabilities ``data[k, starts[b]:starts[b] + lengths[b]]`` there (zero
    ones are ignored). So every kept row sums in the same order as a sweep over the full matrix.

    Args:
        n_states: number of states.
        n_actions: number of actions (a multiple of the block size).
        starts: per block, where its successors start.
        lengths: per block, its number of off-diagonal successors.
        columns: successor states.
        data: probabilities, shape ``(block, len(columns))``.
        p_self: the self-loop probability of each row, or a function giving it for an array of rows.
        allowed: boolean per row: the policy may use it.
        costs: C per row.
        goals: goal states.
        dead: states that cannot reach a goal.
        twins: optional boolean per row: the row is an exact copy (same transitions, bit for bit) of
            the last row of its block, at a cost at least as high, so it is never strictly better. Twins
            of an allowed last row are left out of the sweeps and get their Q at the end.
        cache: optional dict in which the grid's shape is kept and reused while the kept rows and
            their zero entries stay the same (a replan after a feedback change); owned by the caller.
    """
    block = data.shape[0]
    costs = np.asarray(costs, dtype=float)
    if twins is None:
        candidates = allowed
    else:
        blocks = twins.reshape(-1, block) & allowed.reshape(-1, block) & allowed.reshape(-1, block)[:, -1:]
        blocks[:, -1] = False
        twins = blocks.ravel()
        candidates = allowed & ~twins
    rows = np.flatnonzero(candidates)
    escape = 1.0 - (p_self(rows) if callable(p_self) else p_self[rows])
    finite = escape > ESCAPE_EPSILON
    kept_rows = rows[finite]
    inverse = 1.0 / escape[finite]
    flat = data.ravel()
    cached = None if cache is None else cache.get("grid")
    if cached is not None and np.array_equal(cached.kept_rows, kept_rows):
        values = flat[cached.entries]
        if not np.array_equal(cached.nonzero, values != 0):
            cached = None
    else:
        cached = None
    if cached is None:
        cached = _grid_shape(n_states, n_actions, block, kept_rows, starts, lengths, columns, data.shape[1], flat)
        values = flat[cached.entries]
        if cache is not None:
            cache["grid"] = cached
    grid_values = np.empty(cached.target.size)
    grid_values[cached.target] = values[cached.nonzero] * inverse[cached.row_of]
    n_grid = cached.n_slots * n_states
    grid = sp.csr_matrix((grid_values, cached.columns, cached.indptr), shape=(n_grid, n_states))
    grid_cost = np.full(n_grid, np.inf)
    grid_cost[cached.positions] = costs[kept_rows] * inverse
    last_inverse = None
    if twins is not None:
        last_inverse = np.ones(n_states * n_actions // block)
        last_inverse[cached.last_blocks] = inverse[cached.last]
    return PreparedSSP(
        n_states=n_states,
        n_actions=n_actions,
        grid=grid,
        grid_cost=grid_cost,
        n_slots=cached.n_slots,
        kept_rows=kept_rows,
        kept_positions=cached.positions,
        block=block,
        twins=twins,
        last_position=None if twins is None else cached.last_positions,
        last_inverse=last_inverse,
        costs=costs,
        goals=np.asarray(goals, dtype=np.int64),
        dead=np.asarray(dead, dtype=np.int64),
    )


def prepare(ssp: SSP) -> PreparedSSP:
    """The sweep grid of any SSP (no twins)."""
    n_s, n_a = ssp.n_states, ssp.n_actions
    matrix = ssp.transitions
    if not matrix.has_canonical_format:
        matrix = matrix.copy()
        matrix.sum_duplicates()
    entry_rows = np.repeat(np.arange(n_s * n_a), np.diff(matrix.indptr))
    on = matrix.indices == entry_rows // n_a
    p_self = np.bincount(entry_rows[on], weights=matrix.data[on], minlength=n_s * n_a)
    off = ~on
    lengths = np.bincount(entry_rows[off], minlength=n_s * n_a)
    return prepare_rows(
        n_states=n_s,
        n_actions=n_a,
        starts=np.cumsum(lengths) - lengths,
        lengths=lengths,
        columns=matrix.indices[off],
        data=matrix.data[off][None, :],
        p_self=p_self,
        allowed=np.asarray(ssp.allowed, dtype=bool).ravel(),
        costs=ssp.costs.ravel(),
        goals=ssp.goals,
        dead=np.flatnonzero(~ssp.can_reach_goal()),
    )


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


def solve_prepared(
    prep: PreparedSSP,
    *,
    tolerance: float = DEFAULT_TOLERANCE,
    max_iterations: int = 100_000,
    warm_start: np.ndarray | None = None,
) -> Solution:
    """Value iteration on a prepared SSP; see :func:`solve` for the arguments and errors."""
    n_s, n_slots = prep.n_states, prep.n_slots
    grid_cost, dead, goals = prep.grid_cost, prep.dead, prep.goals
    product = _matvec_into(prep.grid)
    values = np.zeros(n_s) if warm_start is None else np.array(warm_start, dtype=float, copy=True)
    values[~np.isfinite(values)] = 0.0
    values[dead] = np.inf
    values[goals] = 0.0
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
                break
        else:
            raise PlanningError(
                f"value iteration did not converge in {max_iterations} sweeps (residual {residual:.3g})"
            )
        product(values, q)
        q_values = _q_values(prep, q)
    q_values = q_values.reshape(n_s, prep.n_actions)
    q_values[np.isnan(q_values)] = np.inf
    policy = np.argmin(q_values, axis=1)
    return Solution(values, q_values, policy, iterations, residual)


def _q_values(prep: PreparedSSP, expected: np.ndarray) -> np.ndarray:
    """Q of every row from the grid's expected successor values (inf for rows neither kept nor twins)."""
    n_rows = prep.n_states * prep.n_actions
    if prep.twins is None or prep.last_position is None or prep.last_inverse is None:
        q = np.full(n_rows, np.inf)
    else:
        # A twin's transitions are its block's last row's: the same sum, plus its own pre-divided cost.
        last = np.where(prep.last_position >= 0, expected[prep.last_position], np.inf)
        q = np.empty(n_rows)
        blocks = q.reshape(-1, prep.block)
        costs = prep.costs.reshape(-1, prep.block)
        for k in range(prep.block - 1):  # column by column: much faster than broadcasting a short axis
            np.multiply(costs[:, k], prep.last_inverse, out=blocks[:, k])
            blocks[:, k] += last
        blocks[:, -1] = np.inf
        np.putmask(q, ~prep.twins, np.inf)
    q[prep.kept_rows] = expected[prep.kept_positions] + prep.grid_cost[prep.kept_positions]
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
    return solve_prepared(prepare(ssp), tolerance=tolerance, max_iterations=max_iterations, warm_start=warm_start)
