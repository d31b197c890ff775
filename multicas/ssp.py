"""Sparse stochastic shortest-path problems (SSPs) and their validation.

An SSP ``<S, A, T, C, s0, goals>`` is stored as a CSR matrix with one row per state-action pair
(row ``s * n_actions + a``) and one column per successor state, so that one sparse matrix-vector
product evaluates every action's expected successor value at once.

>>> import numpy as np, scipy.sparse as sp
>>> T = sp.csr_matrix(np.array([[0.0, 1.0], [0.0, 1.0]]))   # 2 states, 1 action: 0 -> 1, 1 absorbing
>>> ssp = SSP(transitions=T, costs=np.array([[1.0], [0.0]]), goals=np.array([1]), start=0)
>>> ssp.validate()
>>> ssp.n_states, ssp.n_actions
(2, 1)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order
from scipy.sparse.linalg import spsolve

from multicas.errors import ModelError

ROW_SUM_TOLERANCE = 1e-9


@dataclass(eq=False)
class SSP:
    """A sparse SSP.

    Attributes:
        transitions: CSR matrix, shape ``(n_states * n_actions, n_states)``; row ``s * n_actions + a``
            is the successor distribution T(s, a, .). Rows of disallowed actions may be empty.
        costs: immediate costs C(s, a), shape ``(n_states, n_actions)``, non-negative.
        goals: indices of absorbing goal states (value 0).
        start: index of the start state s0.
        allowed: boolean mask ``(n_states, n_actions)`` of actions the policy may use (all by default).
    """

    transitions: sp.csr_matrix
    costs: np.ndarray
    goals: np.ndarray
    start: int
    allowed: np.ndarray | None = None
    _reach: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.transitions = sp.csr_matrix(self.transitions)
        self.costs = np.asarray(self.costs, dtype=float)
        self.goals = np.atleast_1d(np.asarray(self.goals, dtype=np.int64))
        if self.allowed is None:
            self.allowed = np.ones(self.costs.shape, dtype=bool)

    @property
    def n_states(self) -> int:
        """Number of states."""
        return int(self.costs.shape[0])

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return int(self.costs.shape[1])

    def validate(self) -> None:
        """Check shapes, probabilities and that the goal can be reached from the start.

        Raises:
            ModelError: describing the first problem found.
        """
        n_s, n_a = self.n_states, self.n_actions
        if self.transitions.shape != (n_s * n_a, n_s):
            raise ModelError(f"transitions have shape {self.transitions.shape}, expected {(n_s * n_a, n_s)}")
        if self.allowed is None or self.allowed.shape != (n_s, n_a):
            raise ModelError("allowed mask must have shape (n_states, n_actions)")
        if not np.isfinite(self.costs).all() or (self.costs < 0).any():
            raise ModelError("costs must be finite and non-negative")
        if self.transitions.nnz and (self.transitions.data < -ROW_SUM_TOLERANCE).any():
            raise ModelError("negative transition probability")
        sums = np.asarray(self.transitions.sum(axis=1)).ravel().reshape(n_s, n_a)
        bad = self.allowed & (np.abs(sums - 1.0) > 1e-6)
        if bad.any():
            s, a = map(int, np.argwhere(bad)[0])
            raise ModelError(f"transition row of state {s}, action {a} sums to {sums[s, a]:.9g}, not 1")
        if not self.allowed.any(axis=1).all():
            s = int(np.flatnonzero(~self.allowed.any(axis=1))[0])
            raise ModelError(f"state {s} has no allowed action")
        if not (0 <= self.start < n_s) or ((self.goals < 0) | (self.goals >= n_s)).any():
            raise ModelError("start or goal index out of range")
        if not self.can_reach_goal()[self.start]:
            raise ModelError(f"no goal state is reachable from the start state {self.start}")

    def can_reach_goal(self) -> np.ndarray:
        """Boolean mask of the states from which some allowed policy reaches a goal with positive probability."""
        if self._reach is None:
            if self.allowed is None:  # __post_init__ sets it; only a later assignment can clear it
                raise ModelError("allowed mask must have shape (n_states, n_actions)")
            n_s, n_a = self.n_states, self.n_actions
            rows = self.transitions.tocoo()
            keep = self.allowed.ravel()[rows.row] & (rows.data > 0)
            src = rows.row[keep] // n_a
            dst = rows.col[keep]
            # Reverse graph plus a virtual node linked to every goal: BFS from it finds the predecessors.
            virtual = n_s
            graph = sp.csr_matrix(
                (
                    np.ones(len(src) + len(self.goals)),
                    (np.concatenate([dst, np.full(len(self.goals), virtual)]), np.concatenate([src, self.goals])),
                ),
                shape=(n_s + 1, n_s + 1),
            )
            order = breadth_first_order(graph, virtual, directed=True, return_predecessors=False)
            mask = np.zeros(n_s + 1, dtype=bool)
            mask[order] = True
            self._reach = mask[:n_s]
        return self._reach


def policy_values(
    ssp: SSP, policy: np.ndarray, extra_costs: np.ndarray | None = None, *, only_from: np.ndarray | None = None
) -> np.ndarray:
    """V^pi of a deterministic policy, exactly (one sparse linear solve), ``inf`` where it may never arrive.

    ``V(s) = C(s, pi(s)) + extra(s) + sum_s' T(s, pi(s), s') V(s')`` with ``V = 0`` at the goals. A state
    whose policy reaches, with positive probability, a state from which no goal can be reached has an
    infinite expected cost; the linear system is solved on the others. ``policy`` may use actions the SSP
    does not allow (this evaluates what a policy *does*, not what a planner may choose).

    Args:
        ssp: the problem.
        policy: the action of every state, shape ``(n_states,)``.
        extra_costs: an additional cost per state under the policy (default none).
        only_from: the states whose values are wanted, or None (every state): the system is then solved on
            them and the states their policy can reach only (their values do not depend on any other), and
            every other state's value is NaN.
    """
    n_s, n_a = ssp.n_states, ssp.n_actions
    policy = np.asarray(policy, dtype=np.int64)
    if policy.shape != (n_s,) or ((policy < 0) | (policy >= n_a)).any():
        raise ModelError(f"a policy needs one action in 0..{n_a - 1} per state, got shape {policy.shape}")
    rows = np.arange(n_s) * n_a + policy
    goal = np.zeros(n_s, dtype=bool)
    goal[ssp.goals] = True
    fast = _compiled_values(ssp, rows, policy, goal, extra_costs, only_from)
    if fast is not None:
        return fast
    # Every state, or the states reachable from only_from under the policy (a closed system).
    if only_from is None:
        sub = np.arange(n_s)
        moves = ssp.transitions[rows].tocsr()
    else:
        sub = _closure(ssp.transitions, rows, goal, only_from)
        moves = sp.csr_matrix(ssp.transitions[rows[sub]][:, sub])
    costs = ssp.costs[sub, policy[sub]].astype(float)
    if extra_costs is not None:
        costs = costs + np.asarray(extra_costs, dtype=float)[sub]
    moves = sp.csr_matrix(moves.multiply((~goal[sub])[:, None]))  # goals are absorbing at cost 0
    moves.eliminate_zeros()
    costs[goal[sub]] = 0.0
    if only_from is None:
        return _solve_policy(moves, costs, goal)
    values = np.full(n_s, np.nan)
    values[sub] = _solve_policy(moves, costs, goal[sub])
    return values


def _compiled_values(
    ssp: SSP,
    rows: np.ndarray,
    policy: np.ndarray,
    goal: np.ndarray,
    extra_costs: np.ndarray | None,
    only_from: np.ndarray | None,
) -> np.ndarray | None:
    """:func:`policy_values` by :func:`multicas._components.policy_evaluation` (one strongly connected component
    of the policy graph at a time), or None if a component is too large for it (then a sparse solve)."""
    from multicas._components import policy_evaluation  # numba: imported (and compiled) on first use
    from multicas._sweeps import read_only

    n_s = ssp.n_states
    costs = ssp.costs[np.arange(n_s), policy].astype(float)
    if extra_costs is not None:
        costs = costs + np.asarray(extra_costs, dtype=float)
    costs[goal] = 0.0
    roots = np.arange(n_s) if only_from is None else np.array(only_from, dtype=np.int64).ravel()
    matrix = ssp.transitions
    values, complete = policy_evaluation(
        read_only(matrix.indptr), read_only(matrix.indices), read_only(matrix.data), rows, costs, goal, roots
    )
    return values if complete else None


def _closure(transitions: sp.csr_matrix, rows: np.ndarray, goal: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The states reachable from ``starts`` through the rows ``rows[s]`` (goals absorbing), sorted."""
    indptr, indices, data = transitions.indptr, transitions.indices, transitions.data
    seen = {int(s) for s in np.asarray(starts, dtype=np.int64)}
    frontier = list(seen)
    while frontier:
        state = frontier.pop()
        if goal[state]:
            continue
        lo, hi = indptr[rows[state]], indptr[rows[state] + 1]
        for nxt in indices[lo:hi][data[lo:hi] > 0].tolist():
            if nxt not in seen:
                seen.add(nxt)
                frontier.append(nxt)
    return np.array(sorted(seen), dtype=np.int64)


def _solve_policy(moves: sp.csr_matrix, costs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """V of the policy whose transitions (goals absorbing, no goal row) and costs are given."""
    n_s = goal.size
    # States that reach a goal with positive probability (BFS from the goals on the reversed graph) ...
    reverse = moves.T.tocsr()
    arrives = _reached(reverse, np.flatnonzero(goal))
    # ... and the ones that can also reach a state that never arrives: their expected cost is infinite.
    stuck = _reached(reverse, np.flatnonzero(~arrives)) if (~arrives).any() else np.zeros(n_s, dtype=bool)
    values = np.full(n_s, np.inf)
    values[goal] = 0.0
    solve_on = np.flatnonzero(~goal & ~stuck)
    if solve_on.size:
        sub = moves[solve_on][:, solve_on]
        system = sp.identity(solve_on.size, format="csc") - sub.tocsc()
        values[solve_on] = spsolve(system, costs[solve_on])
    return values


def _reached(reverse: sp.csr_matrix, sources: np.ndarray) -> np.ndarray:
    """States from which some state of ``sources`` is reached (breadth first on the reversed graph)."""
    n = reverse.shape[0]
    mask = np.zeros(n, dtype=bool)
    if sources.size == 0:
        return mask
    edges = reverse.tocoo()
    rows = np.concatenate([edges.row, np.full(sources.size, n)])  # node n: a virtual node linked to every source
    cols = np.concatenate([edges.col, sources])
    graph = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n + 1, n + 1))
    order = breadth_first_order(graph, n, directed=True, return_predecessors=False)
    mask[order[order < n]] = True
    return mask
