"""What an authority's answer does to a robot's action: Eq. (1) of Basich et al. (2020) at execution.

| level | answer | the robot's action | waited | signal | status | mu | rho |
|---|---|---|---|---|---|---|---|
| 3 | nobody is asked | happens | no | None | None | mu | rho |
| 0 | ok | happens: the human performs it | no | None | ok | mu | rho |
| 1 | ok, approve | happens | no | approve | ok | mu | rho |
| 1 | ok, disapprove | stays | no | disapprove | ok | mu | rho |
| 2 | ok, none | happens | no | none | ok | mu | rho |
| 2 | ok, override | happens: the human takes over | no | override | ok | mu | rho + override cost |
| 0-2 | busy | stays: the robot waits | yes | None | busy | 0 | 0 |
| 0-2 | timeout / error | stays: no approval | no | None | timeout / error | mu | rho |
| 1-2 | ok with another signal | stays | no | None | error | mu | rho |

mu, rho and the override cost are those of the level in :class:`multicas.autonomy.CostModel`; the domain
cost is the env's. At level 0 the human performs the action, so an ``ok`` answer's signal is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

from multicas.autonomy import CostModel
from multicas.errors import ConfigError
from multicas.types import SIGNALS_AT_LEVEL, AnswerStatus, Level, Signal

_UNSUPERVISED = int(Level.UNSUPERVISED)


@dataclass(frozen=True, slots=True)
class Outcome:
    """How one robot's action at one level turns out after the authority's answer.

    Attributes:
        happens: the robot's domain action is applied to the world.
        waited: the robot did not act because every operator was busy.
        signal: the feedback signal that counts (None at levels 0 and 3 and without a valid answer).
        status: the answer's status as it counts (``error`` for an impossible signal); None at level 3.
        autonomy_cost: mu of this step.
        human_cost: rho of this step, with the override cost after an override.
    """

    happens: bool
    waited: bool
    signal: str | None
    status: AnswerStatus | None
    autonomy_cost: float
    human_cost: float


def resolve_outcome(level: int, status: AnswerStatus | None, signal: str | None, costs: CostModel) -> Outcome:
    """The outcome of acting at ``level`` after an answer with ``status`` and ``signal`` (table above).

    Args:
        level: the level of autonomy, 0..3.
        status: the answer's status; None at level 3, where nobody is asked.
        signal: the answer's signal (None at level 3).
        costs: mu, rho and the override cost.

    Raises:
        ConfigError: a level outside 0..3, or an answer at level 3, or none below it.
    """
    if not 0 <= level <= _UNSUPERVISED:
        raise ConfigError(f"level must lie in 0..{_UNSUPERVISED}, got {level!r}")
    autonomy = float(costs.autonomy_cost[level])
    human = float(costs.human_cost[level])
    if level == _UNSUPERVISED:
        if status is not None or signal is not None:
            raise ConfigError(f"nobody is asked at level {level}: got status {status!r}, signal {signal!r}")
        return Outcome(True, False, None, None, autonomy, human)
    if status is None:
        raise ConfigError(f"an action at level {level} needs the authority's answer status")
    if status is AnswerStatus.BUSY:
        return Outcome(False, True, None, status, 0.0, 0.0)
    if status.refuses:
        return Outcome(False, False, None, status, autonomy, human)
    if level == 0:
        return Outcome(True, False, None, status, autonomy, human)
    if signal not in SIGNALS_AT_LEVEL[level]:
        return Outcome(False, False, None, AnswerStatus.ERROR, autonomy, human)
    if signal == Signal.OVERRIDE:
        human += float(costs.override_cost)
    return Outcome(signal != Signal.DISAPPROVE, False, signal, status, autonomy, human)


#: The inputs of :func:`resolve_outcome` that an authority can produce with a known signal (or none).
OutcomeKey = tuple[int, AnswerStatus | None, str | None]


def outcome_table(costs: CostModel) -> dict[OutcomeKey, Outcome]:
    """:func:`resolve_outcome` for every level, status and known signal (or None), keyed by those three.

    Signals are the plain strings (``Signal.X.value``); a :class:`~multicas.types.Signal` member finds
    the same entry. Level 3 has the single key ``(3, None, None)``.
    """
    signals: tuple[str | None, ...] = (None, *(s.value for s in Signal))
    table: dict[OutcomeKey, Outcome] = {
        (level, status, signal): resolve_outcome(level, status, signal, costs)
        for level in range(_UNSUPERVISED)
        for status in AnswerStatus
        for signal in signals
    }
    table[(_UNSUPERVISED, None, None)] = resolve_outcome(_UNSUPERVISED, None, None, costs)
    return table


__all__ = ["Outcome", "OutcomeKey", "outcome_table", "resolve_outcome"]
