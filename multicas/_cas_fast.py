"""The fast path of :mod:`multicas.cas`: the augmented matrix on a cached pattern, and sweeps without twin rows.

Same values bit for bit as the generic build (:func:`multicas.cas.build_cas` without a layout) and the
generic solver (:func:`multicas.planning.solve`): the sparsity pattern of the augmented matrix depends
only on the domain, so it is computed once per :class:`DomainModel` (a :class:`Layout`) and a build
only fills in the data. Planning then drops *twin* rows from the sweeps: a level whose row is an exact
copy of the same action's level-3 row (level 1 at P(approve) = 1, level 2 at P(no override) = 1,
level 0 where tau = T) and costs at least as much can never be strictly better than level 3 when
level 3 is allowed; its Q is still reported, computed once after convergence. A replan that only
changes feedback values also reuses the last build's compact pattern, grid shape and dead-end set
(each kept per domain while its key - which entries are zero, which rows are kept, goals and edges -
is unchanged). Everything else is computed by the same floating-point operations as the
straightforward implementation, so values, Q, policies and sweep counts are identical.

Who owns what: the data of one build (each level's probabilities at the off-diagonal entries, the
self-loops, which levels are twins) is a :class:`FastData` that the :class:`multicas.cas.CASModel`
of that build carries. The layout is per domain, not per build, so it is kept here, in a table keyed
weakly by the :class:`DomainModel` object: a DomainModel is frozen and compares by identity, so its
layout lives exactly as long as it does, every build and replan over it shares the layout, and another
DomainModel (even with equal arrays) gets its own. It is not an attribute of DomainModel because it is
the planner's representation of the augmented SSP (levels, twin rows, sweep-grid caches), which
:mod:`multicas.domain` does not depend on. The layout assumes that the domain's T and tau are not
edited in place after :func:`multicas.domain.build_domain` (nothing in the package edits them).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order

from multicas.domain import DomainModel
from multicas.grid import PreparedSSP, prepare_rows
from multicas.ssp import SSP
from multicas.types import N_ACTIONS, N_LEVELS


def _positive(x: np.ndarray) -> np.ndarray:
    """``x`` where positive, 0 (or -0) elsewhere, NaN included: the generic build drops such terms before summing."""
    return np.fmax(x, 0.0)


@dataclass(frozen=True, slots=True, eq=False)
class Layout:
    """What of the augmented matrix depends only on the domain (rows ``(s * N_ACTIONS + a) * N_LEVELS + l``).

    Every level's row is supported by T's row of the same state-action (tau keeps a subset of it)
    plus, at level 1, the self-loop. Per T entry the build computes each level's probability; the
    SSP's matrix scatters them into the union pattern below and drops the zeros, the solver reads
    the off-diagonal ones directly.
    """

    n_states: int
    # The SSP matrix: the union pattern (entries sorted by column in every row) and where each part goes.
    indptr: np.ndarray
    indices: np.ndarray
    static_keep: np.ndarray  # the positive entries of levels 0 and 3 (the rest is decided per build)
    level0_h: np.ndarray  # per tau entry: its position in the level-0 row
    level0_data: np.ndarray  # per tau entry: its probability (kept if positive)
    level1_t: np.ndarray  # per T entry: its position in the level-1 row
    level1_stay: np.ndarray  # per state-action: the position of (s, s) in the level-1 row
    level2_t: np.ndarray  # per T entry: its position in the level-2 row
    level3_t: np.ndarray  # per T entry: its position in the level-3 row
    # Per T entry (and one trailing 0 as the "no self-loop entry" sentinel).
    t_sa: np.ndarray
    t_data: np.ndarray
    t_positive: np.ndarray  # level 3's probability, pos(T) (and the sentinel)
    tau_positive: np.ndarray  # level 0's probability, pos(tau), at the T entries (and the sentinel)
    tau_at_t: np.ndarray  # tau(s, a, s') at the entry's column (0 where tau has none)
    self_entry: np.ndarray  # per state-action: its T entry (s, s), or the sentinel
    # The off-diagonal T entries: their number per state-action, where they start, columns, ids.
    off_lengths: np.ndarray
    off_starts: np.ndarray
    off_sa: np.ndarray  # per off-diagonal T entry: its state-action
    off_columns: np.ndarray
    off_entry: np.ndarray
    off_tau: np.ndarray  # level 0's probability at the off-diagonal T entries
    off_t: np.ndarray  # level 3's probability at the off-diagonal T entries
    tau_is_t: np.ndarray  # per state-action: tau's row is bit for bit T's row
    # The reversed successor graph over the off-diagonal T entries (for reachability).
    reverse_indptr: np.ndarray  # per successor state
    reverse_entry: np.ndarray  # off-diagonal entry number
    reverse_source: np.ndarray  # its state
    patterns: dict[str, _Pattern] = field(default_factory=dict)  # the last build's pattern (see _pattern)
    # The last plan's dead states (key: goals and edges; see _dead_states).
    grids: dict[str, Any] = field(default_factory=dict)


_LAYOUTS: weakref.WeakKeyDictionary[DomainModel, Layout | None] = weakref.WeakKeyDictionary()


def layout_of(domain: DomainModel) -> Layout | None:
    """The cached layout of ``domain``, or None if its matrices do not fit the fast path (generic build)."""
    try:
        return _LAYOUTS[domain]
    except KeyError:
        pass
    layout = _make_layout(domain)
    _LAYOUTS[domain] = layout
    return layout


def _make_layout(domain: DomainModel) -> Layout | None:
    n_s = domain.n_states
    n_sa = n_s * N_ACTIONS
    t, h = domain.transitions, domain.human_transitions
    if (
        t.shape != (n_sa, n_s)
        or h.shape != (n_sa, n_s)
        or not t.has_canonical_format
        or not h.has_canonical_format
        or N_LEVELS != 4
        or t.nnz == 0
        or N_LEVELS * (t.nnz + n_sa) >= np.iinfo(np.int32).max
    ):
        return None
    it = np.int32  # every index below fits (checked above); halves the memory a build touches
    t_len, h_len = np.diff(t.indptr).astype(it), np.diff(h.indptr).astype(it)
    # Arrays used as indices on every build are intp (numpy converts any other index type on each use).
    t_sa = np.repeat(np.arange(n_sa), t_len)
    h_sa = np.repeat(np.arange(n_sa), h_len)
    t_state = t_sa // N_ACTIONS
    t_start = t.indptr[:-1].astype(it)
    t_offset = np.arange(t.nnz, dtype=it) - t_start[t_sa]
    h_offset = np.arange(h.nnz, dtype=it) - h.indptr[:-1].astype(it)[h_sa]
    # tau must keep a subset of T's successors (most_likely_outcome does): find each tau entry in T.
    in_t = t_start[h_sa] + h_offset
    rest = np.flatnonzero((h_len != t_len)[h_sa])
    t_keys = t_sa * np.int64(n_s) + t.indices
    h_keys = h_sa[rest] * np.int64(n_s) + h.indices[rest]
    in_t[rest] = np.minimum(np.searchsorted(t_keys, h_keys), t.nnz - 1)
    if (t_sa[in_t] != h_sa).any() or (t.indices[in_t] != h.indices).any():
        return None
    tau_at_t = np.zeros(t.nnz + 1)
    tau_at_t[in_t] = h.data
    t_data = np.append(t.data, 0.0)
    on = t.indices == t_state
    has_self = np.zeros(n_sa, dtype=bool)
    has_self[t_sa[on]] = True
    self_entry = np.full(n_sa, t.nnz, dtype=np.intp)
    self_entry[t_sa[on]] = np.flatnonzero(on)
    n_before_self = np.bincount(t_sa[t.indices < t_state], minlength=n_sa).astype(it)
    # The SSP matrix's union pattern: level 0 = tau's row, 1 = T's row + (s, s), 2 and 3 = T's row.
    indptr = np.zeros(n_sa * N_LEVELS + 1, dtype=it)
    lengths = indptr[1:].reshape(n_sa, N_LEVELS)  # row lengths, turned into row ends in place
    lengths[:, 0] = h_len
    lengths[:, 1] = t_len + ~has_self
    lengths[:, 2] = t_len
    lengths[:, 3] = t_len
    np.cumsum(indptr[1:], out=indptr[1:])
    starts = indptr[:-1].reshape(n_sa, N_LEVELS)
    level0_h = starts[h_sa, 0] + h_offset
    level1_t = (starts[t_sa, 1] + t_offset + (~has_self[t_sa] & (t.indices > t_state))).astype(np.intp)
    level1_stay = (starts[:, 1] + n_before_self).astype(np.intp)
    level2_t = (starts[t_sa, 2] + t_offset).astype(np.intp)
    level3_t = starts[t_sa, 3] + t_offset
    indices = np.empty(int(indptr[-1]), dtype=it)
    indices[level0_h] = h.indices
    indices[level1_stay] = np.arange(n_sa, dtype=it) // N_ACTIONS
    indices[level1_t] = t.indices
    indices[level2_t] = t.indices
    indices[level3_t] = t.indices
    static_keep = np.zeros(indices.size, dtype=bool)
    static_keep[level0_h] = h.data > 0
    static_keep[level3_t] = t.data > 0
    off = np.flatnonzero(~on)
    off_lengths = t_len - has_self
    off_ends = np.cumsum(off_lengths, dtype=it)
    # tau's row is T's row, bit for bit, where both have the same entries and tau copies T's data.
    tau_is_t = h_len == t_len
    tau_is_t[h_sa[h.data != t.data[in_t]]] = False
    # Reverse graph (successor -> off-diagonal entries into it), by a stable sort on the successor.
    off_columns = t.indices[off]
    order = np.argsort(off_columns.astype(np.int16) if n_s <= np.iinfo(np.int16).max else off_columns, kind="stable")
    reverse_indptr = np.zeros(n_s + 1, dtype=it)
    np.cumsum(np.bincount(off_columns, minlength=n_s), out=reverse_indptr[1:])
    return Layout(
        n_states=n_s,
        indptr=indptr,
        indices=indices,
        static_keep=static_keep,
        level0_h=level0_h,
        level0_data=h.data if (h.data > 0).all() else _positive(h.data),
        level1_t=level1_t,
        level1_stay=level1_stay,
        level2_t=level2_t,
        level3_t=level3_t,
        t_sa=t_sa,
        t_data=t_data,
        t_positive=t_data if (t.data > 0).all() else _positive(t_data),
        tau_positive=tau_at_t if (h.data > 0).all() else _positive(tau_at_t),
        tau_at_t=tau_at_t,
        self_entry=self_entry,
        off_lengths=off_lengths,
        off_starts=off_ends - off_lengths,
        off_sa=t_sa[off],
        off_columns=off_columns,
        off_entry=off,
        off_tau=_positive(tau_at_t[off]),
        off_t=_positive(t.data[off]),
        tau_is_t=tau_is_t,
        reverse_indptr=reverse_indptr,
        reverse_entry=order.astype(np.intp),
        reverse_source=(t_state[off][order]).astype(it),
    )


@dataclass(frozen=True, slots=True, eq=False)
class FastData:
    """The fast path's data of one build, computed with its matrix and never written afterwards."""

    layout: Layout
    off_data: np.ndarray  # (N_LEVELS, n_off): each level's probability at the off-diagonal T entries
    self_level1: np.ndarray  # per state-action: level 1's self-loop probability
    self_level2: np.ndarray  # per state-action: level 2's self-loop probability
    approve_one: np.ndarray  # per state-action: P(approve | l1) == 1 (level 1 is a copy of level 3)
    no_override_one: np.ndarray  # per state-action: P(no override | l2) == 1 (level 2 is a copy of level 3)


@dataclass(frozen=True, slots=True, eq=False)
class _Pattern:
    """Which union-pattern entries a build keeps (nonzero), and where each part goes in the compact CSR.

    Index arrays are shared by every matrix built with this pattern, so they are read-only.
    """

    keep: np.ndarray  # per union entry
    indices: np.ndarray
    indptr: np.ndarray
    # Where each part goes in the compact data (one slot past its end for the dropped entries).
    to_level0: np.ndarray  # per tau entry
    to_level1: np.ndarray  # per T entry
    to_stay: np.ndarray  # per state-action: level 1's (s, s)
    to_level2: np.ndarray  # per T entry
    to_level3: np.ndarray  # per T entry


def _pattern(layout: Layout, keep: np.ndarray) -> _Pattern:
    """The cached pattern for ``keep`` (the last one is kept: replans rarely change which entries are zero)."""
    cached = layout.patterns.get("last")
    if cached is not None and np.array_equal(cached.keep, keep):
        return cached
    counts = np.zeros(keep.size + 1, dtype=layout.indptr.dtype)
    np.cumsum(keep, out=counts[1:])
    n_kept = int(counts[-1])
    position = counts[:-1].copy()  # the compact position of each kept entry; the sink for the others
    position[~keep] = n_kept

    def to(positions: np.ndarray) -> np.ndarray:
        return position[positions]

    pattern = _Pattern(
        keep=keep,
        indices=layout.indices[keep],
        indptr=counts[layout.indptr],
        to_level0=to(layout.level0_h),
        to_level1=to(layout.level1_t),
        to_stay=to(layout.level1_stay),
        to_level2=to(layout.level2_t),
        to_level3=to(layout.level3_t),
    )
    for array in (pattern.keep, pattern.indices, pattern.indptr):
        array.flags.writeable = False
    layout.patterns["last"] = pattern
    return pattern


def build_matrix(layout: Layout, feedback: np.ndarray) -> tuple[sp.csr_matrix, FastData]:
    """Eq. (1) on the cached layout, by the same floating-point operations as the generic build.

    Returns the matrix and the fast path's data of the build (see :func:`multicas.cas.build_cas`).
    """
    pairs = np.asarray(feedback).reshape(-1, 2)  # no dtype change: the arithmetic must match the generic build
    approve, no_override = pairs[:, 0], pairs[:, 1]
    n_t = layout.t_sa.size
    level1 = np.empty(n_t + 1)
    level1[:-1] = _positive(approve[layout.t_sa] * layout.t_data[:-1])
    level1[-1] = 0.0
    level2 = np.empty(n_t + 1)
    level2[:-1] = _positive(no_override[layout.t_sa] * layout.t_data[:-1])
    level2[:-1] += _positive((1.0 - no_override)[layout.t_sa] * layout.tau_at_t[:-1])
    level2[-1] = 0.0
    # Level 1's (s, s): T's self-loop part (0 where T has none) plus the disapproval's.
    self_level1 = level1[layout.self_entry] + _positive(1.0 - approve)
    keep = layout.static_keep.copy()
    keep[layout.level1_t] = level1[:-1] > 0
    keep[layout.level1_stay] = self_level1 > 0
    keep[layout.level2_t] = level2[:-1] > 0
    pattern = _pattern(layout, keep)
    data = np.empty(pattern.indices.size + 1)  # every kept entry is written below (the last slot is a sink)
    data[pattern.to_level0] = layout.level0_data
    data[pattern.to_level3] = layout.t_positive[:-1]
    data[pattern.to_level1] = level1[:-1]
    data[pattern.to_stay] = self_level1
    data[pattern.to_level2] = level2[:-1]
    matrix = sp.csr_matrix(
        (data[:-1], pattern.indices, pattern.indptr), shape=(layout.n_states * N_ACTIONS * N_LEVELS, layout.n_states)
    )
    off_data = np.empty((N_LEVELS, layout.off_entry.size))
    off_data[0] = layout.off_tau
    off_data[1] = level1[layout.off_entry]
    off_data[2] = level2[layout.off_entry]
    off_data[3] = layout.off_t
    fast = FastData(layout, off_data, self_level1, level2[layout.self_entry], approve == 1.0, no_override == 1.0)
    return matrix, fast


def prepare(built: FastData, model: SSP) -> PreparedSSP | None:
    """The sweep grid of ``model``, built with the data ``built``, with the twin levels left out.

    The costs, the allowed mask and the goals are ``model``'s (read now); the transitions are those
    ``built`` was computed with, which the caller checks. None if the costs do not have the built shape.
    """
    if model.costs.shape != (built.layout.n_states, N_ACTIONS * N_LEVELS):
        return None
    layout = built.layout
    n_s = layout.n_states
    costs = model.costs.reshape(-1, N_LEVELS)
    allowed = np.asarray(model.allowed, dtype=bool).reshape(-1, N_LEVELS)
    twins = np.empty(allowed.shape, dtype=bool)
    twins[:, 0] = layout.tau_is_t
    twins[:, 1] = built.approve_one
    twins[:, 2] = built.no_override_one
    twins[:, 3] = False
    twins &= costs >= costs[:, 3:]
    return prepare_rows(
        n_states=n_s,
        n_actions=N_ACTIONS * N_LEVELS,
        starts=layout.off_starts,
        lengths=layout.off_lengths,
        columns=layout.off_columns,
        data=built.off_data,
        p_self=_self_loops(layout, built),
        allowed=allowed.ravel(),
        costs=model.costs.ravel(),
        goals=model.goals,
        find_dead=lambda: _dead_states(layout, built, allowed, model.goals),
        twins=twins.ravel(),
    )


def _self_loops(layout: Layout, built: FastData) -> np.ndarray:
    """The self-loop probability of every CAS row (row ``sa * N_LEVELS + level``)."""
    out = np.empty((layout.self_entry.size, N_LEVELS))
    out[:, 0] = layout.tau_positive[layout.self_entry]
    out[:, 1] = built.self_level1
    out[:, 2] = built.self_level2
    out[:, 3] = layout.t_positive[layout.self_entry]
    return out.ravel()


def _dead_states(layout: Layout, built: FastData, allowed: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """States from which no allowed row reaches a goal with positive probability (as SSP.can_reach_goal)."""
    n_s = layout.n_states
    goals = np.asarray(goals, dtype=np.int64)
    # An off-diagonal T entry is an edge if some allowed level puts probability on it.
    # The four levels' flags of a state-action as one 32-bit word: a 1-D gather instead of a slow 2-D one.
    allowed_off = np.ascontiguousarray(allowed).view(np.uint32).ravel()[layout.off_sa].view(bool).reshape(-1, N_LEVELS)
    active = (built.off_data[0] > 0) & allowed_off[:, 0]
    for lvl in range(1, N_LEVELS):
        active |= (built.off_data[lvl] > 0) & allowed_off[:, lvl]
    key = goals.tobytes() + np.packbits(active).tobytes()
    cached = layout.grids.get("dead")
    if cached is not None and cached[0] == key:
        return cached[1]
    keep = active[layout.reverse_entry]
    counts = np.zeros(keep.size + 1, dtype=np.int32)
    np.cumsum(keep, out=counts[1:])
    n_edges = int(counts[-1])
    # Node n_s is a virtual node linked to every goal: the states BFS reaches from it reach a goal.
    indices = np.empty(n_edges + goals.size, dtype=np.int32)
    indices[:n_edges] = layout.reverse_source[keep]
    indices[n_edges:] = goals
    indptr = np.empty(n_s + 2, dtype=np.int32)
    indptr[:-1] = counts[layout.reverse_indptr]
    indptr[-1] = n_edges + goals.size
    graph = sp.csr_matrix((np.ones(indices.size), indices, indptr), shape=(n_s + 1, n_s + 1))
    reached = np.zeros(n_s + 1, dtype=bool)
    reached[breadth_first_order(graph, n_s, directed=True, return_predecessors=False)] = True
    dead = np.flatnonzero(~reached[:n_s])
    dead.flags.writeable = False
    layout.grids["dead"] = (key, dead)
    return dead
