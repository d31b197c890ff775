"""The competence-aware system: the augmented SSP of Eq. (1), built and planned.

With a cost of autonomy that does not depend on the previous level (mu = 0 in the paper's
experiments, or any per-level constant), the level component of S x L never changes a value, so the
CAS is planned over the domain states S with the factored actions A x L (pyCAS did the same). An
augmented action ``a * N_LEVELS + l`` is the domain action ``a`` at level ``l``.

Transition (Eq. 1), with lambda = lambda(. | s, (a, l)) the feedback profile:

* level 0: tau(s, a, s')                                         (the human does it)
* level 1: lambda(approve) T(s, a, s') + lambda(disapprove) [s = s']
* level 2: lambda(none) T(s, a, s') + lambda(override) tau(s, a, s')
* level 3: T(s, a, s')

Cost: C(s, a) + mu(l) + rho(l), plus ``override_cost`` x lambda(override) at level 2.

The feedback profile enters as an array ``feedback`` of shape ``(n_states, N_ACTIONS, 2)`` holding
P(approve | level 1) and P(no override | level 2); state-actions nobody weighs in on have 1.

:func:`build_cas` returns a :class:`CASModel` and :func:`plan` solves it. Both take the fast path of
:mod:`multicas._cas_fast` (a cached per-domain pattern, twin levels left out of the sweeps) when the
domain fits it, with the same values, Q, policies and sweep counts as the generic build below
(:func:`_matrix_generic`, Eq. (1) from COO pieces) and :func:`multicas.planning.solve`. The generic
build stays in this module so that it states the model on its own; the fast path only reproduces it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from multicas._cas_fast import FastData, Layout, build_matrix, layout_of, prepare
from multicas.autonomy import CostModel
from multicas.domain import DomainModel
from multicas.grid import PreparedSSP
from multicas.planning import DEFAULT_TOLERANCE, Solution, solve, solve_prepared
from multicas.ssp import SSP
from multicas.types import N_ACTIONS, N_LEVELS

N_CAS_ACTIONS = N_ACTIONS * N_LEVELS


def no_feedback(n_states: int) -> np.ndarray:
    """A feedback array in which every action is always approved / never overridden."""
    return np.ones((n_states, N_ACTIONS, 2))


@dataclass(eq=False)
class CASModel(SSP):
    """The augmented SSP of Eq. (1) that :func:`build_cas` returns, with the data :func:`plan`'s fast path needs.

    The transition matrix is read-only: its ``data``, ``indices`` and ``indptr`` arrays are not writeable,
    so an in-place edit raises ``ValueError`` instead of leaving the fast path's data describing another
    matrix. ``transitions`` (or one of its arrays) may be replaced by another matrix: :func:`plan` then
    solves the model with the generic solver. The costs and the allowed mask are read when planning, so
    changing them after the build is honoured on either path.

    Attributes:
        fast: the fast path's data (:class:`multicas._cas_fast.FastData`), set by :func:`build_cas`; None
            if the domain does not fit the fast path, which leaves the generic solver.
    """

    fast: FastData | None = field(default=None, repr=False, kw_only=True)
    _matrix: tuple[sp.csr_matrix, np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, init=False, repr=False
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        matrix = self.transitions
        for array in (matrix.data, matrix.indices, matrix.indptr):
            array.flags.writeable = False
        self._matrix = (matrix, matrix.data, matrix.indices, matrix.indptr)

    def has_built_matrix(self) -> bool:
        """Whether ``transitions`` is still the matrix the model was built with (the same arrays)."""
        matrix, built = self.transitions, self._matrix
        return (
            built is not None
            and built[0] is matrix
            and built[1] is matrix.data
            and built[2] is matrix.indices
            and built[3] is matrix.indptr
        )

    def _prepared(self) -> PreparedSSP | None:
        """The fast path's sweep grid, or None if the model has no fast-path data or another matrix."""
        if self.fast is None or not self.has_built_matrix():
            return None
        return prepare(self.fast, self)


def _matrix_generic(domain: DomainModel, feedback: np.ndarray) -> sp.csr_matrix:
    """Eq. (1) as a CSR matrix, from COO pieces (used when the domain does not fit the cached layout)."""
    n_s = domain.n_states
    n_sa = n_s * N_ACTIONS
    t = domain.transitions.tocoo()
    h = domain.human_transitions.tocoo()
    approve = feedback[..., 0].ravel()
    no_override = feedback[..., 1].ravel()
    sa = np.arange(n_sa)
    stay_col = sa // N_ACTIONS
    rows = np.concatenate(
        [
            h.row * N_LEVELS + 0,
            t.row * N_LEVELS + 1,
            sa * N_LEVELS + 1,
            t.row * N_LEVELS + 2,
            h.row * N_LEVELS + 2,
            t.row * N_LEVELS + 3,
        ]
    )
    cols = np.concatenate([h.col, t.col, stay_col, t.col, h.col, t.col])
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
    nonzero = data > 0
    return sp.csr_matrix((data[nonzero], (rows[nonzero], cols[nonzero])), shape=(n_sa * N_LEVELS, n_s))


def _built(layout: Layout, feedback: np.ndarray) -> tuple[sp.csr_matrix, FastData]:
    """:func:`multicas._cas_fast.build_matrix`, reused for the same read-only feedback array.

    A replan after a refusal, and the next episode's first plan, use the feedback the previous build did:
    the matrix (read-only) and its data are shared by those models. A writeable array is built every time.
    """
    cached = layout.grids.get("build")
    if cached is not None and cached[0] is feedback and not feedback.flags.writeable:
        return cached[1], cached[2]
    matrix, fast = build_matrix(layout, feedback)
    if not feedback.flags.writeable:
        layout.grids["build"] = (feedback, matrix, fast)
    return matrix, fast


def build_cas(
    domain: DomainModel,
    feedback: np.ndarray,
    allowed: np.ndarray,
    goals: np.ndarray,
    start: int,
    costs: CostModel = CostModel(),
) -> CASModel:
    """The augmented SSP of Eq. (1) as a sparse SSP over S with actions A x L.

    Args:
        domain: the domain model (T, tau, C).
        feedback: P(approve | l1), P(no override | l2), shape (n_states, N_ACTIONS, 2).
        allowed: boolean (n_states, N_ACTIONS, N_LEVELS) of allowed levels (kappa, plus any bans).
        goals: goal state numbers.
        start: start state number.
        costs: the linear cost model.
    """
    n_s = domain.n_states
    layout = layout_of(domain)
    fast = None
    if layout is None:
        matrix = _matrix_generic(domain, feedback)
    else:
        matrix, fast = _built(layout, feedback)
    level_cost = costs.level_costs()
    cost = np.empty((n_s, N_ACTIONS, N_LEVELS))
    for lvl in range(N_LEVELS):  # level by level: much faster than broadcasting over a short last axis
        np.add(domain.costs, level_cost[lvl], out=cost[:, :, lvl])
    cost[:, :, 2] += costs.override_cost * (1.0 - feedback[..., 1])
    return CASModel(
        transitions=matrix,
        costs=cost.reshape(n_s, N_CAS_ACTIONS),
        goals=goals,
        start=start,
        allowed=allowed.reshape(n_s, N_CAS_ACTIONS).copy(),
        fast=fast,
    )


@dataclass(frozen=True, slots=True)
class Plan:
    """A solved CAS: values, Q over (a, l) and the chosen (action, level) per state."""

    solution: Solution
    action: np.ndarray  # (n_states,) domain action
    level: np.ndarray  # (n_states,) level of autonomy

    @property
    def values(self) -> np.ndarray:
        """V(s)."""
        return self.solution.values

    @property
    def q(self) -> np.ndarray:
        """Q(s, (a, l)) of allowed levels (inf elsewhere), shape (n_states, N_ACTIONS, N_LEVELS)."""
        return self.solution.q_values.reshape(-1, N_ACTIONS, N_LEVELS)


def plan(
    ssp: SSP,
    *,
    warm_start: np.ndarray | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    method: str = "gauss-seidel",
) -> Plan:
    """Solve a CAS and split its policy into action and level.

    A :class:`CASModel` from :func:`build_cas` whose matrix is still the one built is solved on the fast
    path (twin levels left out of the sweeps); any other SSP with ``N_CAS_ACTIONS`` actions (a plain
    :class:`SSP`, a model whose matrix was replaced) by :func:`multicas.planning.solve`. On the same
    model both give the same values, Q, policy and sweep count. ``method``: see
    :data:`multicas.planning.SWEEP_METHODS`.
    """
    prepared = ssp._prepared() if isinstance(ssp, CASModel) else None
    if prepared is None:
        solution = solve(ssp, warm_start=warm_start, tolerance=tolerance, method=method)
    else:
        solution = solve_prepared(prepared, warm_start=warm_start, tolerance=tolerance, method=method)
    action, level = np.divmod(solution.policy, N_LEVELS)
    return Plan(solution, action, level)


def _level_rows(only: np.ndarray) -> np.ndarray:
    """The CAS rows of every level of the state-actions marked in ``only``, in row order."""
    sa = np.flatnonzero(np.asarray(only, dtype=bool).ravel())
    return (sa[:, None] * N_LEVELS + np.arange(N_LEVELS)[None, :]).ravel()


def all_level_q(ssp: SSP, values: np.ndarray, only: np.ndarray | None = None) -> np.ndarray:
    """Q(s, (a, l)) for every level, allowed or not, given V; shape (n_states, N_ACTIONS, N_LEVELS).

    ``only``: boolean (n_states, N_ACTIONS): compute the levels of these state-actions only (the same
    numbers), inf elsewhere; None computes every state-action.
    """
    from multicas._sweeps import read_only, row_q  # numba: imported (and compiled) on first use

    n_s = ssp.n_states
    n_rows = n_s * ssp.n_actions
    rows = np.arange(n_rows) if only is None else _level_rows(only)
    matrix = ssp.transitions
    costs = np.ascontiguousarray(ssp.costs, dtype=float).ravel()
    values = np.ascontiguousarray(values, dtype=float)
    got = row_q(
        read_only(matrix.indptr),
        read_only(matrix.indices),
        read_only(matrix.data),
        read_only(costs),
        read_only(values),
        rows,
        ssp.n_actions,
    )
    if only is None:
        q = got
    else:
        q = np.full(n_rows, np.inf)
        q[rows] = got
    return q.reshape(n_s, N_ACTIONS, N_LEVELS)


def pair_q(
    domain: DomainModel,
    feedback: np.ndarray,
    values: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    costs: CostModel = CostModel(),
) -> np.ndarray:
    """Q(s, (a, l)) at every level of the pairs ``(states[i], actions[i])``, given V, under ``feedback``.

    The numbers :func:`all_level_q` gives at those rows of ``build_cas(domain, feedback, ...)`` (every level,
    allowed or not; self-loops in closed form), from the domain's T and tau rows of the pairs alone, without
    building the model. Shape ``(len(states), N_LEVELS)``.
    """
    states, actions = np.asarray(states, dtype=np.int64), np.asarray(actions, dtype=np.int64)
    values = np.asarray(values, dtype=float)

    t_stay, t_next, t_dead = _row_parts(domain.transitions, values, states, actions)
    h_stay, h_next, h_dead = _row_parts(domain.human_transitions, values, states, actions)
    approve, no_override = feedback[states, actions, 0], feedback[states, actions, 1]
    level_cost = costs.level_costs()
    base = domain.costs[states, actions]
    # Per level: the cost, the expected next value (self-loops aside), the probability of staying, dead ends.
    levels = (
        (base + level_cost[0], h_next, h_stay, h_dead),
        (base + level_cost[1], approve * t_next, approve * t_stay + (1.0 - approve), (approve > 0) & t_dead),
        (
            base + level_cost[2] + costs.override_cost * (1.0 - no_override),
            no_override * t_next + (1.0 - no_override) * h_next,
            no_override * t_stay + (1.0 - no_override) * h_stay,
            ((no_override > 0) & t_dead) | ((no_override < 1) & h_dead),
        ),
        (base + level_cost[3], t_next, t_stay, t_dead),
    )
    q = np.empty((states.size, N_LEVELS))
    for lvl, (cost, expected, p_stay, dead) in enumerate(levels):
        escape = 1.0 - p_stay
        with np.errstate(divide="ignore", invalid="ignore"):
            q[:, lvl] = np.where(dead | (escape <= 1e-12), np.inf, (cost + expected) / escape)
    return q


def _row_parts(
    matrix: sp.csr_matrix, values: np.ndarray, states: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pair, of its row in ``matrix`` (T or tau): the probability of staying, ``sum_{s' != s} P V(s')`` and
    whether it puts probability on a state of infinite value."""
    from multicas._sweeps import read_only, row_parts  # numba: imported (and compiled) on first use

    return row_parts(
        read_only(matrix.indptr),
        read_only(matrix.indices),
        read_only(matrix.data),
        read_only(np.asarray(values, dtype=float)),
        states * N_ACTIONS + actions,
        states,
    )
