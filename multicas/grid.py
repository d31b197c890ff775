"""The planner's sweep grid: an SSP's useful rows laid out for the sweeps of :mod:`multicas.planning`.

The solver only carries *useful* rows: a disallowed action or a pure self-loop is worth ``inf`` and is
left out, and a caller may name *twin* rows (an exact copy of another row of the same state with a
cost at least as high, so never strictly better; see :mod:`multicas._cas_fast`), which are left
out of the sweeps and get their Q once at the end. The useful rows are laid out slot-major on a grid
of ``n_slots x n_states`` rows (row ``slot * n_states + s``; slots a state does not use are empty with
cost ``inf``), so the minimum over a state's rows is over ``n_slots`` rows ``n_states`` apart. Self-loops
are divided out: a row that stays with probability ``p`` has ``T / (1 - p)`` off the diagonal and cost
``C / (1 - p)``, the closed form of "retry until it leaves".
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from multicas.ssp import SSP

#: Grid shapes kept per cache (a fleet's robots share a domain, each with its own kappa and bans).
GRID_SHAPES = 16

#: An action whose probability of leaving its state is at most this is treated as a pure self-loop (inf).
ESCAPE_EPSILON = 1e-12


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
    cache: dict[str, Any] | None = None,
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
        cache: optional dict in which the shapes of the last :data:`GRID_SHAPES` grids are kept (by their
            kept rows) and reused while the kept rows and their zero entries are the same (a replan after a
            feedback change, or another robot's plan with the same kappa); owned by the caller.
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
    shapes: OrderedDict[bytes, _GridShape] | None = None
    key = b""
    cached = None
    if cache is not None:
        shapes = cache.setdefault("grids", OrderedDict())
        key = hashlib.blake2b(kept_rows.tobytes(), digest_size=16).digest()
        cached = shapes.get(key)
    if cached is not None and np.array_equal(cached.kept_rows, kept_rows):
        values = flat[cached.entries]
        if not np.array_equal(cached.nonzero, values != 0):
            cached = None
    else:
        cached = None
    if cached is None:
        cached = _grid_shape(n_states, n_actions, block, kept_rows, starts, lengths, columns, data.shape[1], flat)
        values = flat[cached.entries]
    if shapes is not None:
        shapes[key] = cached
        shapes.move_to_end(key)
        while len(shapes) > GRID_SHAPES:
            shapes.popitem(last=False)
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
