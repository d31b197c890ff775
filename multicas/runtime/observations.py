"""A robot's observations as world messages carry them (:mod:`multicas.runtime.world_messages`), with total
decoders, and the checks every decoder of those messages shares.

At a reset the world sends each robot its pose, the episode's globals, its task and goal; after a step, the
outcome of the step (pose, answer status and signal, the operator, the action, level and features where it
acted, whether it waited or reached its goal, the reward, the action the world applied). Every agent
process decodes its robots' observations every step, so the step decoder checks each field in line.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar, cast

from multicas.errors import TransportError
from multicas.feedback import KIND_OF_ACTION
from multicas.types import ACTIONS, AnswerStatus, Signal, StepInfo
from multicas.validation import MAX_COUNTER, is_clean, text_map, validate_id

T = TypeVar("T")
_STATUS_OF = {s.value: s for s in AnswerStatus}
_SIGNAL_OF = {s.value: s for s in Signal}


def reset_observation(pose: Sequence[Any], globals_: Mapping[str, str], task: tuple[str, str], goal: Any) -> dict:
    """A robot's observation at a reset, as a world message carries it."""
    return {"pose": _pose_out(pose), "globals": dict(globals_), "task": list(task), "goal": [int(g) for g in goal]}


def step_observation(info: Mapping[str, Any], reward: float, executed: int) -> dict:
    """A robot's observation after a step (``executed``: the env action the world applied for it).

    The episode's globals came with the reset (they do not change within an episode); the features where
    the robot acted come only with an obstacle action (``open``, ``cross``: the only ones a record holds).
    """
    status = info["status"]
    return {
        "pose": _pose_out(info["pose"]),
        "status": None if status is None else str(status.value),
        "signal": None if info["signal"] is None else str(info["signal"]),
        "operator": info["operator"],
        "action": info["action"],
        "level": int(info["level"]),
        "features": dict(info["features"]) if info["action"] in KIND_OF_ACTION else {},
        "step": int(info["step"]),
        "waited": bool(info["waited"]),
        "at_goal": bool(info["at_goal"]),
        "reward": float(reward),
        "executed": int(executed),
    }


def decode_reset(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A reset observation as the agent's ResetInfo (plus ``task``); TransportError with the reason."""
    return total(where, _decode_reset, data, where)


def _decode_reset(data: Mapping[str, Any], where: str) -> dict[str, Any]:
    task = data.get("task")
    goal = data.get("goal")
    if not isinstance(task, list) or len(task) != 2 or not all(isinstance(t, str) and is_clean(t) for t in task):
        raise TransportError(f"{where}: task must be [start office, goal office]")
    if not isinstance(goal, list) or len(goal) != 2 or not all(type(g) is int and 0 <= g < 10_000 for g in goal):
        raise TransportError(f"{where}: goal must be [row, col]")
    return {
        "pose": _pose_in(data.get("pose"), where),
        "globals": text_map(data.get("globals"), f"{where}: globals"),
        "task": (task[0], task[1]),
        "goal": (goal[0], goal[1]),
    }


def decode_step(
    data: Mapping[str, Any], where: str, globals_: Mapping[str, str] | None = None
) -> tuple[StepInfo, float]:
    """A step observation as the agent's StepInfo (with the episode's ``globals_``) and the reward;
    TransportError with the reason."""
    return total(where, _decode_step, data, where, globals_ or {})


def _decode_step(data: Mapping[str, Any], where: str, globals_: Mapping[str, str]) -> tuple[StepInfo, float]:
    # Every agent process decodes its robots' observations every step: checks in line, no helpers per field.
    get = data.get
    status, signal, operator, action = get("status"), get("signal"), get("operator"), get("action")
    if status is not None:
        status = _STATUS_OF.get(status) if type(status) is str else None
        if status is None:
            raise TransportError(f"{where}: unknown status {str(get('status'))[:40]!r}")
    if signal is not None:
        signal = _SIGNAL_OF.get(signal) if type(signal) is str else None
        if signal is None:
            raise TransportError(f"{where}: unknown signal {str(get('signal'))[:40]!r}")
    if operator is not None:
        operator = checked_id(operator, "operator")
    if type(action) is not str or action not in ACTIONS:
        raise TransportError(f"{where}: unknown action {str(action)[:40]!r}")
    level, step, executed = get("level"), get("step"), get("executed")
    for name, value in (("level", level), ("step", step), ("executed", executed)):
        if type(value) is not int or not 0 <= value <= MAX_COUNTER:
            raise TransportError(f"{where}: {name} must be a counter")
    waited, at_goal = get("waited"), get("at_goal")
    if type(waited) is not bool or type(at_goal) is not bool:
        raise TransportError(f"{where}: waited and at_goal must be booleans")
    info = {
        "pose": _pose_in(get("pose"), where),
        "globals": dict(globals_),
        "status": status,
        "signal": signal,
        "operator": operator,
        "action": action,
        "level": level,
        "cost": {"domain": 0.0, "autonomy": 0.0, "human": 0.0},
        "features": text_map(get("features"), f"{where}: features"),
        "step": step,
        "executed": executed,
        "waited": waited,
        "at_goal": at_goal,
    }
    # Every key of StepInfo is set above (with its value checked), plus the step's `executed` count.
    return cast(StepInfo, info), _number(get("reward"), f"{where}: reward")


def total(kind: str, decode: Callable[..., T], *args: Any) -> T:
    """``decode(*args)``, with every error of a malformed value turned into a one-line TransportError."""
    try:
        return decode(*args)
    except TransportError:
        raise
    except (ValueError, TypeError, AttributeError, KeyError, IndexError, RecursionError) as err:
        raise TransportError(f"{kind}: {type(err).__name__}: {str(err)[:200]}") from None


@functools.lru_cache(maxsize=4096)
def known_id(value: str, what: str) -> str:
    """:func:`~multicas.validation.validate_id`, remembered (the ids of a run come back every step)."""
    return validate_id(value, what)


def checked_id(value: object, what: str) -> str:
    """:func:`known_id` for any value (only strings are remembered)."""
    if not isinstance(value, str):
        return validate_id(value, what)
    return known_id(value, what)


def _pose_out(pose: Sequence[Any]) -> list[Any]:
    return [int(pose[0]), int(pose[1]), int(pose[2]), str(pose[3])]


def _pose_in(value: object, where: str) -> tuple[int, int, int, str]:
    if type(value) is list and len(value) == 4:
        row, col, heading, dyn = value
        if (
            type(row) is int
            and type(col) is int
            and type(heading) is int
            and -1 <= row < 10_000
            and -1 <= col < 10_000
            and -1 <= heading < 10_000
            and type(dyn) is str
            and is_clean(dyn)
        ):
            return (row, col, heading, dyn)
    raise TransportError(f"{where}: pose must be [row, col, heading, dynamic value]")


def _number(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TransportError(f"{where} must be a number")
    number = float(value)
    if math.isinf(number) and number < 0:
        raise TransportError(f"{where} must not be -inf")
    return number
