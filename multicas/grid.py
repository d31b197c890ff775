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

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from multicas.ssp import SSP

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
        find_dead: gives the state numbers that cannot reach a goal (value inf); see :meth:`dead`.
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
    find_dead: Callable[[], np.ndarray]
    _dead: np.ndarray | None = field(default=None, init=False, repr=False)

    def dead(self) -> np.ndarray:
        """The states that cannot reach a goal, found on first use: the synchronous sweeps need them up front,
        the default solver's setup finds every infinite state itself (a superset) and never asks."""
        if self._dead is None:
            object.__setattr__(self, "_dead", np.asarray(self.find_dead(), dtype=np.int64))
        assert self._dead is not None
        return self._dead


def prepare_rows(
    *,
    n_states: int,
    n_actions: int,
    starts: np.ndarray,
    lengths: np.ndarray,
    columns: np.ndarray,
    data: np.ndarray,
    p_self: np.ndarray,
    allowed: np.ndarray,
    costs: np.ndarray,
    goals: np.ndarray,
    find_dead: Callable[[], np.ndarray],
    twins: np.ndarray | None = None,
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
        p_self: the self-loop probability of each row.
        allowed: boolean per row: the policy may use it.
        costs: C per row.
        goals: goal states.
        find_dead: gives the states that cannot reach a goal (called only if a solver needs them).
        twins: optional boolean per row: the row is an exact copy (same transitions, bit for bit) of
            the last row of its block, at a cost at least as high, so it is never strictly better. Twins
            of an allowed last row are left out of the sweeps and get their Q at the end.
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
    from multicas._sweeps import build_grid, read_only  # numba: imported (and compiled) on first use

    p_all = np.asarray(p_self, dtype=float)
    ro = read_only
    built = build_grid(
        n_states,
        n_actions,
        ro(np.asarray(starts, dtype=np.int64)),
        ro(np.asarray(lengths, dtype=np.int64)),
        ro(np.asarray(columns, dtype=np.int64)),
        ro(np.ascontiguousarray(data, dtype=float)),
        ro(p_all),
        ro(np.ascontiguousarray(candidates, dtype=bool)),
        ro(costs),
        ESCAPE_EPSILON,
    )
    indptr, indices, values, grid_cost, n_slots, kept_rows, kept_positions, last_position, last_inverse = built
    grid = sp.csr_matrix((values, indices, indptr), shape=(n_slots * n_states, n_states))
    return PreparedSSP(
        n_states=n_states,
        n_actions=n_actions,
        grid=grid,
        grid_cost=grid_cost,
        n_slots=int(n_slots),
        kept_rows=kept_rows,
        kept_positions=kept_positions,
        block=block,
        twins=twins,
        last_position=None if twins is None else last_position,
        last_inverse=None if twins is None else last_inverse,
        costs=costs,
        goals=np.asarray(goals, dtype=np.int64),
        find_dead=find_dead,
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
        find_dead=lambda: np.flatnonzero(~ssp.can_reach_goal()),
    )
