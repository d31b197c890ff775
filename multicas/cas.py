"""The competence-aware system: the augmented SSP of Eq. (1), competence and level-optimality.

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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from multicas.autonomy import CostModel
from multicas.domain import DomainModel
from multicas.planning import DEFAULT_TOLERANCE, Solution, solve
from multicas.ssp import SSP
from multicas.types import N_ACTIONS, N_LEVELS

N_CAS_ACTIONS = N_ACTIONS * N_LEVELS


def no_feedback(n_states: int) -> np.ndarray:
    """A feedback array in which every action is always approved / never overridden."""
    return np.ones((n_states, N_ACTIONS, 2))


def build_cas(
    domain: DomainModel,
    feedback: np.ndarray,
    allowed: np.ndarray,
    goals: np.ndarray,
    start: int,
    costs: CostModel = CostModel(),
) -> SSP:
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
    n_sa = n_s * N_ACTIONS
    t = domain.transitions.tocoo()
    h = domain.human_transitions.tocoo()
    approve = feedback[..., 0].ravel()
    no_override = feedback[..., 1].ravel()
    sa = np.arange(n_sa)
    stay_col = sa // N_ACTIONS
    rows = np.concatenate([
        h.row * N_LEVELS + 0,
        t.row * N_LEVELS + 1, sa * N_LEVELS + 1,
        t.row * N_LEVELS + 2, h.row * N_LEVELS + 2,
        t.row * N_LEVELS + 3,
    ])
    cols = np.concatenate([h.col, t.col, stay_col, t.col, h.col, t.col])
    data = np.concatenate([
        h.data,
        approve[t.row] * t.data, 1.0 - approve,
        no_override[t.row] * t.data, (1.0 - no_override[h.row]) * h.data,
        t.data,
    ])
    nonzero = data > 0
    matrix = sp.csr_matrix((data[nonzero], (rows[nonzero], cols[nonzero])), shape=(n_sa * N_LEVELS, n_s))
    level_cost = np.asarray(costs.human_cost) + np.asarray(costs.autonomy_cost)
    cost = domain.costs[:, :, None] + level_cost[None, None, :]
    cost = np.broadcast_to(cost, (n_s, N_ACTIONS, N_LEVELS)).copy()
    cost[:, :, 2] += costs.override_cost * (1.0 - feedback[..., 1])
    return SSP(
        transitions=matrix,
        costs=cost.reshape(n_s, N_CAS_ACTIONS),
        goals=goals,
        start=start,
        allowed=allowed.reshape(n_s, N_CAS_ACTIONS).copy(),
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


def plan(ssp: SSP, *, warm_start: np.ndarray | None = None, tolerance: float = DEFAULT_TOLERANCE) -> Plan:
    """Solve a CAS built by :func:`build_cas` and split its policy into action and level."""
    solution = solve(ssp, warm_start=warm_start, tolerance=tolerance)
    action, level = np.divmod(solution.policy, N_LEVELS)
    return Plan(solution, action, level)


def all_level_q(ssp: SSP, values: np.ndarray) -> np.ndarray:
    """Q(s, (a, l)) for every level, allowed or not, given V; shape (n_states, N_ACTIONS, N_LEVELS)."""
    full = SSP(ssp.transitions, ssp.costs, ssp.goals, ssp.start)
    n_s = ssp.n_states
    coo = full.transitions.tocoo()
    on_diag = coo.col == coo.row // ssp.n_actions
    p_self = np.bincount(coo.row[on_diag], weights=coo.data[on_diag], minlength=coo.shape[0])
    off = sp.csr_matrix((coo.data[~on_diag], (coo.row[~on_diag], coo.col[~on_diag])), shape=coo.shape)
    finite = np.where(np.isfinite(values), values, 0.0)
    expected = off @ finite
    dead = (off @ (~np.isfinite(values)).astype(float)) > 0
    escape = 1.0 - p_self
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(escape > 1e-12, (full.costs.ravel() + expected) / np.where(escape > 1e-12, escape, 1.0), np.inf)
    q[dead] = np.inf
    return q.reshape(n_s, N_ACTIONS, N_LEVELS)


def truth_allowed(flagged: np.ndarray, true_feedback: np.ndarray, raise_gate: float = 0.95) -> np.ndarray:
    """The levels the truth may use: 0-2 everywhere, 3 where the human would not override (>= raise_gate).

    Under Eq. (1) an unsupervised action has no consequence in the model, so without a gate level 3
    would always look best; the truth uses the same gate as the kappa update, applied to the TRUE
    feedback distribution. Unflagged state-actions allow every level.
    """
    allowed = np.ones((*flagged.shape, N_LEVELS), dtype=bool)
    allowed[..., N_LEVELS - 1] = ~flagged | (true_feedback[..., 1] >= raise_gate)
    return allowed


@dataclass(frozen=True, slots=True)
class Competence:
    """The true competence chi for one goal: Q under the true feedback and the truth's levels."""

    q: np.ndarray  # (n_complete_states, N_ACTIONS, N_LEVELS), inf where the truth forbids a level
    obstacle_states: np.ndarray  # complete-model obstacle state numbers

    def best_level(self) -> np.ndarray:
        """chi(s, a): the least-cost level per (state, action)."""
        return np.argmin(self.q, axis=2)

    def level_optimal(self, states: np.ndarray, actions: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """Whether (a, l) is at the competence level of ``states`` (ties within 1e-9 count as optimal)."""
        q = self.q[states, actions, :]
        chosen = q[np.arange(len(states)), levels]
        return np.isfinite(chosen) & (chosen <= q.min(axis=1) + 1e-9)


def competence(
    complete: DomainModel,
    true_feedback: np.ndarray,
    goals: np.ndarray,
    start: int,
    costs: CostModel = CostModel(),
    raise_gate: float = 0.95,
) -> Competence:
    """Solve the CAS of the complete model under the TRUE feedback and return chi (via its Q)."""
    allowed = truth_allowed(complete.flagged, true_feedback, raise_gate)
    ssp = build_cas(complete, true_feedback, allowed, goals, start, costs)
    solved = solve(ssp)
    q = all_level_q(ssp, solved.values)
    q = np.where(allowed, q, np.inf)
    return Competence(q=q, obstacle_states=complete.obstacle_states)


def level_optimality(
    truth: Competence, projection: np.ndarray, robot_plan: Plan, states: np.ndarray | None = None
) -> float:
    """Share of complete obstacle states (or of ``states``) where the robot's plan acts at its competence.

    Args:
        truth: the competence on the complete model.
        projection: complete state -> robot state (:meth:`DomainModel.project`).
        robot_plan: the robot's current plan on its own model.
        states: complete state numbers to score (all obstacle states by default).
    """
    states = truth.obstacle_states if states is None else np.asarray(states, dtype=np.int64)
    if states.size == 0:
        return float("nan")
    robot_states = projection[states]
    ok = truth.level_optimal(states, robot_plan.action[robot_states], robot_plan.level[robot_states])
    return float(ok.mean())
