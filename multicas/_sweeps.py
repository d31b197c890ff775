"""The planner's compiled sweeps (numba, ``nogil``, cached on disk): the loops of :mod:`multicas.planning`.

A campus CAS has a few thousand states, but a plan is a hundred of them long: synchronous numpy sweeps
move values one state per sweep and each pays a dozen calls' overhead on small arrays. Here:

* :func:`build_grid` lays the useful rows out on the grid (two passes over the rows);
* :func:`sweep_setup` finds the states of finite value, a proper first policy and the sweep order
  (breadth first from the goals);
* :func:`sweep` updates every state in place, in that order (Gauss-Seidel), and records the greedy row;
  between sweeps the planner evaluates that policy exactly (:func:`multicas._components.evaluate`);
* :func:`q_table` computes every row's Q and the greedy action once the values have converged;
  :func:`row_q` the Q of given rows of a plain CSR matrix (the kappa update's levels).

Every kernel takes the planner's slot-major grid (:mod:`multicas.grid`: row ``slot * n_states + s``,
successor probabilities already divided by ``1 - p_self``, ``inf`` cost on empty slots) as raw CSR
arrays, read-only (:func:`read_only`: numba compiles once per argument type, and that includes it). Each
row's Q sums its successors in CSR order and adds its cost last, as a CSR product does. The kernels are
compiled on their first call in an environment (about 10 s) and loaded from numba's cache afterwards
(well under a second).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from multicas._components import INF, filled


def read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array``. Numba compiles a kernel once per argument type and read-only is part
    of the type (whether an array is writable depends on where it came from: a cached domain array is
    not, a fresh one is): the callers pass every shared input through this, so each kernel compiles once."""
    view = array.view()
    view.flags.writeable = False
    return view


@numba.njit(cache=True, nogil=True)
def sweep_setup(
    indptr: np.ndarray,
    indices: np.ndarray,
    cost: np.ndarray,
    n_states: int,
    n_slots: int,
    goals: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the sweeps need before they start: (order, finite, first_policy).

    * ``finite``: the states whose optimal value is finite: the goals, and the states from which the goal
      can be reached by rows all of whose successors have a finite value themselves (found by repeated
      breadth-first searches on the reversed grid, dropping what a search does not reach). Any other state
      risks, under every policy, a state from which the goal is never reached, and is worth inf.
    * ``first_policy``: for each finite non-goal state, the grid row through which the last search reached
      it (-1 elsewhere). Each such row reaches a state nearer the goal with positive probability and stays
      among finite states, so from every finite state the goal is reachable under this policy: it is
      proper, and its exact values are finite upper bounds to start from.
    * ``order``: the finite non-goal states, in the order the search reached them (a state after the states
      it reaches in fewest steps), which is the order of every sweep.
    """
    # Reverse adjacency (successor -> the rows that reach it), by counting sort.
    degree = np.zeros(n_states + 1, dtype=np.int64)
    for r in range(n_slots * n_states):
        for j in range(indptr[r], indptr[r + 1]):
            degree[indices[j] + 1] += 1
    for t in range(n_states):
        degree[t + 1] += degree[t]
    fill = degree[:-1].copy()
    source = np.empty(degree[n_states], dtype=np.int64)  # the row
    source_state = np.empty(degree[n_states], dtype=np.int64)  # and its state (no division in the search)
    for k in range(n_slots):
        for state in range(n_states):
            r = k * n_states + state
            for j in range(indptr[r], indptr[r + 1]):
                t = indices[j]
                source[fill[t]] = r
                source_state[fill[t]] = state
                fill[t] += 1
    alive = np.ones(n_states, dtype=np.bool_)  # the first search drops the states that never reach a goal
    is_goal = np.zeros(n_states, dtype=np.bool_)
    is_goal[goals] = True
    alive[goals] = True
    usable = np.zeros(n_slots * n_states, dtype=np.bool_)
    first_policy = filled(n_states, -1)
    queue = np.empty(n_states, dtype=np.int64)
    seen = np.zeros(n_states, dtype=np.bool_)
    tail = 0
    changed = True
    while changed:
        for k in range(n_slots):
            for state in range(n_states):
                r = k * n_states + state
                ok = alive[state] and not is_goal[state] and cost[r] != INF
                for j in range(indptr[r], indptr[r + 1]):
                    if not alive[indices[j]]:
                        ok = False
                usable[r] = ok
        seen[:] = False
        first_policy[:] = -1
        head = tail = 0
        for g in goals:
            if not seen[g]:
                seen[g] = True
                queue[tail] = g
                tail += 1
        while head < tail:
            t = queue[head]
            head += 1
            for j in range(degree[t], degree[t + 1]):
                r = source[j]
                if usable[r]:
                    state = source_state[j]
                    if not seen[state]:
                        seen[state] = True
                        first_policy[state] = r
                        queue[tail] = state
                        tail += 1
        changed = False
        for state in range(n_states):
            if alive[state] and not seen[state]:
                alive[state] = False
                changed = True
    order = np.empty(tail, dtype=np.int64)
    k = 0
    for i in range(tail):
        if not is_goal[queue[i]]:
            order[k] = queue[i]
            k += 1
    return order[:k], alive, first_policy


@numba.njit(cache=True, nogil=True)
def sweep(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    cost: np.ndarray,
    n_states: int,
    n_slots: int,
    order: np.ndarray,
    values: np.ndarray,
    policy: np.ndarray,
) -> float:
    """One in-place sweep; ``policy[s]`` gets the grid row of the best slot (-1 if none is finite)."""
    residual = 0.0
    for s in order:
        best = INF
        best_row = -1
        for k in range(n_slots):
            r = k * n_states + s
            c = cost[r]
            if c == INF:
                continue
            acc = 0.0
            for j in range(indptr[r], indptr[r + 1]):
                acc += data[j] * values[indices[j]]
            q = acc + c
            if q < best:
                best = q
                best_row = r
        policy[s] = best_row
        old = values[s]
        if best != old:
            change = abs(best - old)
            if change > residual:  # inf when a value turns finite or infinite
                residual = change
            values[s] = best
    return residual


@numba.njit(cache=True, nogil=True)
def q_table(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    grid_cost: np.ndarray,
    values: np.ndarray,
    n_states: int,
    n_actions: int,
    kept_rows: np.ndarray,
    kept_positions: np.ndarray,
    block: int,
    twins: np.ndarray,
    last_position: np.ndarray,
    last_inverse: np.ndarray,
    costs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Q of every row (``s * n_actions + a``) and the greedy action per state (lowest index on ties).

    A kept row's Q is its grid row's product with ``values`` plus its grid cost; a twin's is its own cost
    times its block's last row's ``1 / (1 - p_self)`` plus that row's product (the same transitions, bit for
    bit); any other row is inf, and so is a NaN. ``twins`` may be empty (no twins).
    """
    n_grid = indptr.size - 1
    expected = np.empty(n_grid)
    for r in range(n_grid):
        acc = 0.0
        for j in range(indptr[r], indptr[r + 1]):
            acc += data[j] * values[indices[j]]
        expected[r] = acc
    n_rows = n_states * n_actions
    q = np.empty(n_rows)
    q[:] = INF
    if twins.size:
        for b in range(n_rows // block):
            pos = last_position[b]
            last = expected[pos] if pos >= 0 else INF
            for k in range(block - 1):
                row = b * block + k
                if twins[row]:
                    q[row] = costs[row] * last_inverse[b] + last
    for i in range(kept_rows.size):
        pos = kept_positions[i]
        q[kept_rows[i]] = expected[pos] + grid_cost[pos]
    policy = np.zeros(n_states, dtype=np.int64)
    for s in range(n_states):
        best = INF
        best_a = 0
        for a in range(n_actions):
            value = q[s * n_actions + a]
            if value != value:  # NaN
                value = INF
                q[s * n_actions + a] = value
            if value < best:
                best = value
                best_a = a
        policy[s] = best_a
    return q, policy


@numba.njit(cache=True, nogil=True)
def row_parts(
    indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, values: np.ndarray, rows: np.ndarray, owners: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per CSR row ``rows[i]`` of state ``owners[i]``: the probability of staying, ``sum_{s' != s} T V(s')``
    (summed in CSR order) and whether the row puts probability on a state of infinite value."""
    stay = np.zeros(rows.size)
    acc = np.zeros(rows.size)
    dead = np.zeros(rows.size, dtype=np.bool_)
    for i in range(rows.size):
        r, s = rows[i], owners[i]
        for j in range(indptr[r], indptr[r + 1]):
            t = indices[j]
            if t == s:
                stay[i] += data[j]
            elif data[j] != 0.0:
                value = values[t]
                if math.isinf(value):
                    dead[i] = True
                else:
                    acc[i] += data[j] * value
    return stay, acc, dead


@numba.njit(cache=True, nogil=True)
def row_q(
    indptr: np.ndarray,
    indices: np.ndarray,
    data: np.ndarray,
    costs: np.ndarray,
    values: np.ndarray,
    rows: np.ndarray,
    n_actions: int,
) -> np.ndarray:
    """Q of the plain CSR rows ``rows`` (row ``s * n_actions + a``) given V, self-loops in closed form.

    ``(C + sum_{s' != s} T V(s')) / (1 - p_self)``, summed in CSR order; inf if the row never leaves
    (``1 - p_self <= 1e-12``) or puts probability on a state of infinite value.
    """
    stay, acc, dead = row_parts(indptr, indices, data, values, rows, rows // n_actions)
    out = np.empty(rows.size)
    for i in range(rows.size):
        escape = 1.0 - stay[i]
        out[i] = INF if dead[i] or escape <= 1e-12 else (costs[rows[i]] + acc[i]) / escape
    return out


@numba.njit(cache=True, nogil=True)
def build_grid(
    n_states: int,
    n_actions: int,
    starts: np.ndarray,
    lengths: np.ndarray,
    columns: np.ndarray,
    data: np.ndarray,
    p_self: np.ndarray,
    candidates: np.ndarray,
    costs: np.ndarray,
    epsilon: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sweep grid of :func:`multicas.grid.prepare_rows`, in two passes over the candidate rows.

    Returns (indptr, indices, values, grid_cost, n_slots, kept_rows, kept_positions, last_position,
    last_inverse): a candidate row that leaves its state (``1 - p_self > epsilon``) is kept, at slot = its
    rank among its state's kept rows; its nonzero off-diagonal entries, in order, divided by
    ``1 - p_self``, and its cost likewise. ``last_position`` / ``last_inverse``: per block of ``data.shape[0]``
    rows, the grid row and ``1 / (1 - p_self)`` of its last row (-1 and 1 if that row is not kept).
    """
    block = data.shape[0]
    n_rows = n_states * n_actions
    kept_rows = np.empty(n_rows, dtype=np.int64)
    kept_positions = np.empty(n_rows, dtype=np.int64)
    inverse = np.empty(n_rows)
    slot_count = np.zeros(n_states, dtype=np.int64)
    n_kept = 0
    for r in range(n_rows):
        if not candidates[r]:
            continue
        escape = 1.0 - p_self[r]
        if escape > epsilon:
            s = r // n_actions
            kept_rows[n_kept] = r
            kept_positions[n_kept] = slot_count[s]  # the slot for now; the grid row once n_slots is known
            inverse[n_kept] = 1.0 / escape
            slot_count[s] += 1
            n_kept += 1
    n_slots = 1
    for s in range(n_states):
        if slot_count[s] > n_slots:
            n_slots = slot_count[s]
    n_grid = n_slots * n_states
    row_length = np.zeros(n_grid, dtype=np.int64)
    for i in range(n_kept):
        r = kept_rows[i]
        position = kept_positions[i] * n_states + r // n_actions
        kept_positions[i] = position
        b, k = r // block, r % block
        count = 0
        for j in range(starts[b], starts[b] + lengths[b]):
            if data[k, j] != 0.0:
                count += 1
        row_length[position] = count
    indptr = np.zeros(n_grid + 1, dtype=np.int64)
    for g in range(n_grid):
        indptr[g + 1] = indptr[g] + row_length[g]
    indices = np.empty(indptr[n_grid], dtype=np.int64)
    values = np.empty(indptr[n_grid])
    grid_cost = np.empty(n_grid)
    grid_cost[:] = INF
    n_blocks = n_rows // block
    last_position = filled(n_blocks, -1)
    last_inverse = np.ones(n_blocks)
    for i in range(n_kept):
        r = kept_rows[i]
        position = kept_positions[i]
        b, k = r // block, r % block
        at = indptr[position]
        for j in range(starts[b], starts[b] + lengths[b]):
            if data[k, j] != 0.0:
                indices[at] = columns[j]
                values[at] = data[k, j] * inverse[i]
                at += 1
        grid_cost[position] = costs[r] * inverse[i]
        if k == block - 1:
            last_position[b] = position
            last_inverse[b] = inverse[i]
    return (
        indptr,
        indices,
        values,
        grid_cost,
        n_slots,
        kept_rows[:n_kept].copy(),
        kept_positions[:n_kept].copy(),
        last_position,
        last_inverse,
    )
