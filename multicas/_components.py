"""Exact values of a fixed policy, one strongly connected component at a time (numba kernels).

A policy's values solve ``V = c + P V``. Its graph (each state to the successors of the row it takes) is
split into strongly connected components by Tarjan's algorithm, which completes a component only after
every component it leads to: so each component is solved once the values of its exits are known. On a
campus almost every component is a single state (one backup, or the closed form of a self-loop); the
rest are small loops of stochastic states (retry at a door, wait at a crosswalk), solved by dense
elimination. A component that never leaves is singular: the policy never arrives there, and the value
is inf. Used by the planner's policy iteration (:func:`evaluate`, on the sweep grid) and by the
truth-side scoring of a robot's policy (:func:`policy_evaluation`, on a plain CSR matrix).
"""

from __future__ import annotations

import math

import numba
import numpy as np

INF = math.inf

#: A component up to this size is solved exactly (dense elimination, cubic in its size); a larger one is
#: left to the caller (the planner's sweeps, or a sparse solve).
MAX_EXACT_COMPONENT = 256


@numba.njit(cache=True, nogil=True)
def filled(n: int, value: int) -> np.ndarray:
    """An int64 array of ``n`` copies of ``value`` (a loop: cheaper for numba to compile than np.full)."""
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = value
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _push(
    v: int,
    counter: int,
    top: int,
    depth: int,
    index_of: np.ndarray,
    low: np.ndarray,
    stack: np.ndarray,
    on_stack: np.ndarray,
    call_node: np.ndarray,
) -> tuple[int, int, int]:
    """Tarjan's visit of ``v``: number it, stack it, and enter it (the caller sets its first edge)."""
    index_of[v] = low[v] = counter
    stack[top] = v
    on_stack[v] = True
    call_node[depth] = v
    return counter + 1, top + 1, depth + 1


@numba.njit(cache=True, nogil=True)
def components(
    indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, rows: np.ndarray, skip: np.ndarray, roots: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The strongly connected components reachable from ``roots``, exits first: (members, bounds).

    State ``v`` leads to the columns of CSR row ``rows[v]`` (none if ``rows[v] < 0``), except zero
    entries, itself and the states marked in ``skip``. Component ``i`` is ``members[bounds[i]:bounds[i+1]]``;
    every component a component leads to comes before it.
    """
    n = rows.size
    index_of = filled(n, -1)
    low = np.zeros(n, dtype=np.int64)
    on_stack = np.zeros(n, dtype=np.bool_)
    stack = np.empty(n, dtype=np.int64)
    call_node = np.empty(n, dtype=np.int64)
    call_edge = np.empty(n, dtype=np.int64)
    members = np.empty(n, dtype=np.int64)
    bounds = np.empty(n + 1, dtype=np.int64)
    bounds[0] = 0
    n_members = n_components = depth = top = counter = 0
    for root in roots:
        if index_of[root] >= 0 or skip[root]:
            continue
        counter, top, depth = _push(root, counter, top, depth, index_of, low, stack, on_stack, call_node)
        call_edge[depth - 1] = indptr[rows[root]] if rows[root] >= 0 else 0
        while depth > 0:
            v = call_node[depth - 1]
            r = rows[v]
            e = call_edge[depth - 1]
            if r >= 0 and e < indptr[r + 1]:
                call_edge[depth - 1] = e + 1
                w = indices[e]
                if w == v or skip[w] or data[e] <= 0.0:
                    continue
                if index_of[w] < 0:
                    counter, top, depth = _push(w, counter, top, depth, index_of, low, stack, on_stack, call_node)
                    call_edge[depth - 1] = indptr[rows[w]] if rows[w] >= 0 else 0
                elif on_stack[w] and index_of[w] < low[v]:
                    low[v] = index_of[w]
                continue
            depth -= 1
            if depth > 0:
                u = call_node[depth - 1]
                if low[v] < low[u]:
                    low[u] = low[v]
            if low[v] != index_of[v]:
                continue
            while True:
                top -= 1
                m = stack[top]
                on_stack[m] = False
                members[n_members] = m
                n_members += 1
                if m == v:
                    break
            n_components += 1
            bounds[n_components] = n_members
    return members[:n_members], bounds[: n_components + 1]


@numba.njit(cache=True, nogil=True)
def _eliminate(a: np.ndarray, b: np.ndarray) -> bool:
    """Solve ``a x = b`` in place (``b`` becomes ``x``) by Gaussian elimination with partial pivoting.

    False if ``b`` is not finite or ``a`` is singular (a pivot below 1e-12: a loop that never leaves).
    """
    k = b.size
    for i in range(k):
        if not math.isfinite(b[i]):
            return False
    for col in range(k):
        pivot = col
        for i in range(col + 1, k):
            if abs(a[i, col]) > abs(a[pivot, col]):
                pivot = i
        if abs(a[pivot, col]) < 1e-12:
            return False
        if pivot != col:
            for j in range(k):
                a[col, j], a[pivot, j] = a[pivot, j], a[col, j]
            b[col], b[pivot] = b[pivot], b[col]
        for i in range(col + 1, k):
            f = a[i, col] / a[col, col]
            if f != 0.0:
                for j in range(col, k):
                    a[i, j] -= f * a[col, j]
                b[i] -= f * b[col]
    for i in range(k - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, k):
            acc -= a[i, j] * b[j]
        b[i] = acc / a[i, i]
    return True


@numba.njit(cache=True, nogil=True, inline="always")
def _backup(
    m: int, indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, r: int, cost: float, values: np.ndarray
) -> float:
    """The value of a component of one state ``m`` taking row ``r``: one backup, with the closed form of
    its self-loop (inf if it never leaves)."""
    stay = acc = 0.0
    for j in range(indptr[r], indptr[r + 1]):
        if data[j] > 0.0:
            if indices[j] == m:
                stay += data[j]
            else:
                acc += data[j] * values[indices[j]]
    escape = 1.0 - stay
    return (acc + cost) / escape if escape > 1e-12 else INF


@numba.njit(cache=True, nogil=True)
def _solve(
    members: np.ndarray,
    lo: int,
    hi: int,
    local: np.ndarray,
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    rows: np.ndarray,
    cost: np.ndarray,
    values: np.ndarray,
) -> None:
    """Write the exact values of the component ``members[lo:hi]`` into ``values``, its exits' already there.

    A single state is one backup (with the closed form of its self-loop, inf if it never leaves); a loop
    is ``(I - P_cc) V = c + P_out V_out`` by elimination, inf if singular or an exit is inf. ``cost[s]``
    is the cost of state ``s``'s row; ``local`` is all -1 (and left so).
    """
    k = hi - lo
    if k == 1:
        m = members[lo]
        values[m] = _backup(m, indptr, indices, data, rows[m], cost[m], values)
        return
    a = np.zeros((k, k))
    b = np.empty(k)
    for i in range(k):
        local[members[lo + i]] = i
    for i in range(k):
        m = members[lo + i]
        r = rows[m]
        a[i, i] = 1.0
        rhs = cost[m]
        for j in range(indptr[r], indptr[r + 1]):
            t = indices[j]
            if data[j] <= 0.0:
                continue
            if local[t] >= 0:
                a[i, local[t]] -= data[j]
            else:
                rhs += data[j] * values[t]
        b[i] = rhs
    ok = _eliminate(a, b)
    for i in range(k):
        values[members[lo + i]] = b[i] if ok else INF
        local[members[lo + i]] = -1


@numba.njit(cache=True, nogil=True)
def evaluate(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    cost: np.ndarray,
    order: np.ndarray,
    fixed: np.ndarray,
    policy: np.ndarray,
    values: np.ndarray,
) -> None:
    """Replace the planner's ``values`` by the exact values of ``policy`` (grid rows) where it arrives.

    ``fixed`` states (goals, infinite states) keep their values and are not followed. Each value written
    is the policy's, an upper bound of the optimum, so the sweeps that follow move down towards it. A loop
    that never arrives (an improper policy) keeps its swept values, and so does a component larger than
    :data:`MAX_EXACT_COMPONENT`; so do the states upstream of either.
    """
    n = values.size
    members, bounds = components(indptr, indices, data, policy, fixed, order)
    exact = values.copy()
    trusted = np.ones(n, dtype=np.bool_)  # exact[] holds a value other states may build on
    state_cost = np.zeros(n)
    for s in order:
        if policy[s] >= 0:
            state_cost[s] = cost[policy[s]]
    local = filled(n, -1)
    for c in range(bounds.size - 1):
        lo, hi = bounds[c], bounds[c + 1]
        usable = hi - lo <= MAX_EXACT_COMPONENT
        for i in range(lo, hi):
            r = policy[members[i]]
            if r < 0:
                usable = False
            else:
                for j in range(indptr[r], indptr[r + 1]):
                    if not trusted[indices[j]]:
                        usable = False
        if not usable:
            for i in range(lo, hi):
                trusted[members[i]] = False
            continue
        if hi - lo == 1:  # the common case, without a call (each array argument of a call costs refcounts)
            m = members[lo]
            exact[m] = _backup(m, indptr, indices, data, policy[m], state_cost[m], exact)
        else:
            _solve(members, lo, hi, local, indptr, indices, data, policy, state_cost, exact)
        for i in range(lo, hi):
            m = members[i]
            if math.isfinite(exact[m]):
                values[m] = exact[m]
            else:
                exact[m] = values[m]
                trusted[m] = False


@numba.njit(cache=True, nogil=True)
def policy_evaluation(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    rows: np.ndarray,
    costs: np.ndarray,
    goal: np.ndarray,
    roots: np.ndarray,
) -> tuple[np.ndarray, bool]:
    """V of a deterministic policy on a plain CSR matrix (self-loops included), from the states ``roots``.

    ``rows[s]`` is the matrix row the policy takes in ``s`` and ``costs[s]`` its cost; goals are absorbing at
    0. Only the states reachable from ``roots`` are computed (the others are NaN); a state that may reach a
    loop that never arrives is inf. Returns (values, complete): ``complete`` is False if a component was
    larger than :data:`MAX_EXACT_COMPONENT` (the values are then unusable: the caller solves another way).
    """
    n = rows.size
    followed = rows.copy()
    for s in range(n):
        if goal[s]:
            followed[s] = -1
    values = np.empty(n)
    values[:] = np.nan
    members, bounds = components(indptr, indices, data, followed, np.zeros(n, dtype=np.bool_), roots)
    local = filled(n, -1)
    for c in range(bounds.size - 1):
        lo, hi = bounds[c], bounds[c + 1]
        if hi - lo > MAX_EXACT_COMPONENT:
            return values, False
        if hi - lo == 1:
            m = members[lo]
            values[m] = 0.0 if goal[m] else _backup(m, indptr, indices, data, rows[m], costs[m], values)
        else:
            _solve(members, lo, hi, local, indptr, indices, data, rows, costs, values)
    return values, True
