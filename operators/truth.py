"""The answer key: the operators' TRUE feedback distribution on the complete campus model.

Used only to measure (competence chi, level-optimality), never by the learning code. With many
operators the truth depends on who answers a robot:

* ``fixed`` assignment: the robot's own operator's distribution;
* ``round_robin`` / ``least_busy``: every available operator answers a share of the requests in the long
  run, so the truth is the uniform mixture of the pool's operators' P(yes).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from multicas.autonomy import CostModel
from multicas.campus import KINDS, Campus
from multicas.competence import Competence, competence
from multicas.domain import DomainModel, build_domain, complete_features
from multicas.types import ACTIONS, N_ACTIONS
from operators.pool import OperatorPool, true_feedback


class TrueFeedback:
    """Exact P(yes) of every operator in every obstacle state of the complete model, and competence."""

    def __init__(self, pool: OperatorPool, complete: DomainModel) -> None:
        self.pool = pool
        self.complete = complete
        states = complete.obstacle_states
        self._states = states
        self._actions = complete.obstacle_action[states]
        features = [complete.features(int(s)) for s in states]
        names = [ACTIONS[int(a)] for a in self._actions]
        #: (n_operators, n_obstacle_states) exact P(approve) = P(no override).
        self.p_yes = np.array([true_feedback(op, features, names) for op in pool.operators])
        self._cache: dict[tuple[bytes, tuple[int, ...]], Competence] = {}

    def weights(self, robot: int) -> np.ndarray:
        """Operator weights in the truth of ``robot`` under the pool's assignment policy."""
        n = len(self.pool.operators)
        if self.pool.assignment == "fixed":
            w = np.zeros(n)
            w[self.pool.ids.index(self.pool.fixed_operator(robot).id)] = 1.0
            return w
        return np.full(n, 1.0 / n)

    def feedback(self, weights: Sequence[float] | np.ndarray) -> np.ndarray:
        """The true feedback array (n_states, N_ACTIONS, 2) of an operator mixture (same at both levels)."""
        out = np.ones((self.complete.n_states, N_ACTIONS, 2))
        p = np.asarray(weights) @ self.p_yes
        out[self._states, self._actions, 0] = p
        out[self._states, self._actions, 1] = p
        return out

    def competence(
        self, robot: int, goal: tuple[int, int], costs: CostModel = CostModel(), raise_gate: float = 0.95
    ) -> Competence:
        """chi for ``robot`` and a goal cell (cached per operator mixture and goal)."""
        w = self.weights(robot)
        key = (w.tobytes(), goal)
        if key not in self._cache:
            goals = self.complete.goal_states(*goal)
            self._cache[key] = competence(self.complete, self.feedback(w), goals, int(goals[0]), costs, raise_gate)
        return self._cache[key]


def complete_model(campus: Campus) -> DomainModel:
    """The complete model of ``campus``: every feature of its complete feature space active."""
    return build_domain(campus, complete_features(campus))


def causal_features(pool: OperatorPool, campus: Campus) -> dict[str, frozenset[str]]:
    """Per obstacle kind, the features some operator's rules use that the robots do not start with.

    This is what a correct discovery adds (and nothing else): read off the pool file on the truth side,
    for measuring only. A global feature named in a kind's rules counts for that kind.
    """
    out: dict[str, frozenset[str]] = {}
    for kind in KINDS:
        named = {f for op in pool.operators for clause in op.rules.get(kind, ()) for f in clause}
        out[kind] = frozenset(named - set(campus.active_features(kind)))
    return out
