"""Small shared vocabulary: levels of autonomy, feedback signals, answer statuses, actions, headings, and
the typed step and reset infos of the campus environment (the env fills them, the agents read them)."""

from __future__ import annotations

import dataclasses
from enum import IntEnum, StrEnum
from typing import Any, TypedDict


class Level(IntEnum):
    """Levels of autonomy L of the paper (section "Example of a CAS")."""

    NO_AUTONOMY = 0  # the human performs the action
    VERIFIED = 1  # ask first: approve / disapprove
    SUPERVISED = 2  # act while the human watches: none / override
    UNSUPERVISED = 3  # act alone, nobody is involved


LEVELS: tuple[Level, ...] = tuple(Level)
N_LEVELS = len(LEVELS)


class Signal(StrEnum):
    """Feedback signals Sigma: approve/disapprove only at level 1, override/none only at level 2."""

    APPROVE = "approve"
    DISAPPROVE = "disapprove"
    OVERRIDE = "override"
    NONE = "none"

    @property
    def is_yes(self) -> bool:
        """True for the signals that let the robot's own action happen (approve, none)."""
        return self in (Signal.APPROVE, Signal.NONE)


#: Signals possible at each level; level 0 and level 3 produce no signal.
SIGNALS_AT_LEVEL: dict[int, tuple[Signal, Signal]] = {
    1: (Signal.APPROVE, Signal.DISAPPROVE),
    2: (Signal.NONE, Signal.OVERRIDE),
}


def signal_for(level: int, yes: bool) -> Signal:
    """The signal that means ``yes`` (approve / no override) or ``no`` at ``level`` (1 or 2)."""
    pair = SIGNALS_AT_LEVEL[level]
    return pair[0] if yes else pair[1]


#: Domain actions. Moves are deterministic; ``open`` and ``cross`` are the obstacle actions.
ACTIONS: tuple[str, ...] = ("north", "east", "south", "west", "open", "cross", "wait")
N_ACTIONS = len(ACTIONS)
ACTION_INDEX: dict[str, int] = {name: i for i, name in enumerate(ACTIONS)}
OPEN = ACTION_INDEX["open"]
CROSS = ACTION_INDEX["cross"]
WAIT = ACTION_INDEX["wait"]

#: Headings, indexed like the four move actions (north, east, south, west).
HEADINGS: tuple[str, ...] = ("north", "east", "south", "west")
MOVE_DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (0, 1), (1, 0), (0, -1))

#: The obstacle kinds a campus knows, and the action each one needs.
OBSTACLE_ACTION: dict[str, str] = {"door": "open", "crosswalk": "cross"}


class AnswerStatus(StrEnum):
    """How an authority answered a feedback query.

    ``ok``: an operator answered; ``busy``: every operator is busy, the robot waits this step;
    ``timeout``: nobody answered in time, which counts as no approval; ``error``: the query failed
    otherwise (rejected, malformed reply), also no approval.
    """

    OK = "ok"
    BUSY = "busy"
    TIMEOUT = "timeout"
    ERROR = "error"

    @property
    def refuses(self) -> bool:
        """True for the statuses that count as no approval (timeout, error)."""
        return self in (AnswerStatus.TIMEOUT, AnswerStatus.ERROR)


#: A robot's pose as the world reports it: (row, col, heading or -1, door state / traffic value or "").
Pose = tuple[int, int, int, str]


class CostParts(TypedDict):
    """The parts of one step's cost (the reward is minus their sum)."""

    domain: float
    autonomy: float
    human: float


class StepInfo(TypedDict):
    """What the env reports for one robot after a step (see the env card of ``campus_delivery_v0``).

    ``signal`` is None at levels 0 and 3 and whenever no operator answered; ``status`` is None when no
    human was involved (level 3); ``features`` are the complete features where the action was taken,
    before moving; ``pose`` is the pose after the step.
    """

    signal: str | None
    operator: str | None
    status: AnswerStatus | None
    action: str
    level: int
    cost: CostParts
    features: dict[str, str]
    pose: Pose
    globals: dict[str, str]
    waited: bool
    step: int
    at_goal: bool


class ResetInfo(TypedDict):
    """What the env reports for one robot after a reset: where it is, its task, the episode's globals."""

    pose: Pose
    globals: dict[str, str]
    start: tuple[int, int]
    goal: tuple[int, int]
    episode: int


def shallow_fields(obj: Any) -> dict[str, Any]:
    """A dataclass instance's fields as a dict, values as they are: ``dataclasses.asdict`` deep-copies every
    value, which made it a tenth of a fleet run's time on the feedback hot path (a query per answer)."""
    return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
