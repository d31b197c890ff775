"""Small shared vocabulary: levels of autonomy, feedback signals, actions and headings."""

from __future__ import annotations

from enum import IntEnum, StrEnum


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
