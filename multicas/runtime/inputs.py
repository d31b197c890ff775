"""Checks of a run's inputs that need more than one file, or the model built from them.

* The campus: every office must be reachable from every other *in the robots' model* (the loader
  already checks the grid; this also covers doors and crosswalks the model cannot pass), or a run
  would plan with an infinite expected cost.
* The pool: ``response_steps`` within :data:`MAX_RESPONSE_STEPS`; the ``robots`` lists of fixed
  assignment must name robots of the run (0 .. robots - 1), each at most once, and only under fixed
  assignment.

Every failure is a :class:`~multicas.errors.ConfigError` naming the file and the key.
"""

from __future__ import annotations

from multicas.campus import Campus
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.ssp import SSP
from operators.pool import OperatorPool

#: The longest an operator may take to answer, in env steps (an episode has at most 100,000 steps).
MAX_RESPONSE_STEPS = 10_000


def check_campus_for_run(campus: Campus) -> None:
    """Every office of ``campus`` can reach every other in the robots' domain model.

    Raises:
        ConfigError: naming the file and the first unreachable pair.
    """
    domain = build_domain(campus)
    for goal, cell in campus.offices.items():
        ssp = SSP(
            transitions=domain.transitions,
            costs=domain.costs,
            goals=domain.goal_states(*cell),
            start=domain.cell_state(*cell),
        )
        reach = ssp.can_reach_goal()
        for start, at in campus.offices.items():
            if not reach[domain.cell_state(*at)]:
                raise ConfigError(f"{campus.source}: grid: office {goal!r} cannot be reached from office {start!r}")


def check_pool_for_run(pool: OperatorPool, robots: int) -> None:
    """The pool fits a run of ``robots`` robots (see the module docstring).

    Raises:
        ConfigError: naming the pool file, the operator and the key.
    """
    seen: dict[int, str] = {}
    for op in pool.operators:
        steps = op.response_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= MAX_RESPONSE_STEPS:
            raise ConfigError(
                f"{pool.source}: operator {op.id}.response_steps: expected an integer in 0..{MAX_RESPONSE_STEPS}"
            )
        where = f"{pool.source}: operator {op.id}.robots"
        if op.robots and pool.assignment != "fixed":
            raise ConfigError(f'{where}: only allowed with [pool] assignment = "fixed" (it is {pool.assignment!r})')
        for robot in op.robots:
            if isinstance(robot, bool) or not isinstance(robot, int):
                raise ConfigError(f"{where}: {robot!r} is not a robot number")
            if not 0 <= robot < robots:
                raise ConfigError(f"{where}: robot {robot} does not exist (the run has robots 0..{robots - 1})")
            if robot in seen:
                raise ConfigError(f"{where}: robot {robot} is served by {seen[robot]} already")
            seen[robot] = op.id
