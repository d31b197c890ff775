"""The env's actions: one integer per (domain action, level of autonomy) pair."""

from __future__ import annotations

import operator as _operator

from multicas.errors import ConfigError
from multicas.types import ACTION_INDEX, ACTIONS, N_ACTIONS, N_LEVELS

#: Size of the action space: every (domain action, level) pair.
N_ENV_ACTIONS = N_ACTIONS * N_LEVELS


def encode_action(action: str | int, level: int) -> int:
    """The env action for domain ``action`` (name or index in ACTIONS) at ``level`` (0..3).

    Raises:
        ConfigError: for an unknown action or level.
    """
    if isinstance(action, str):
        if action not in ACTION_INDEX:
            raise ConfigError(f"unknown action {action!r} (known: {', '.join(ACTIONS)})")
        index = ACTION_INDEX[action]
    else:
        index = _operator.index(action)
        if not 0 <= index < N_ACTIONS:
            raise ConfigError(f"action index must lie in 0..{N_ACTIONS - 1}, got {index}")
    level = _operator.index(level)
    if not 0 <= level < N_LEVELS:
        raise ConfigError(f"level must lie in 0..{N_LEVELS - 1}, got {level}")
    return index * N_LEVELS + level


def decode_action(value: int) -> tuple[int, int]:
    """(domain action index, level) of an env action.

    Raises:
        ConfigError: if ``value`` is not an integer in 0..27.
    """
    try:
        v = _operator.index(value)
    except TypeError as err:
        raise ConfigError(f"an action must be an integer, got {value!r}") from err
    if not 0 <= v < N_ENV_ACTIONS:
        raise ConfigError(f"an action must lie in 0..{N_ENV_ACTIONS - 1}, got {v}")
    return divmod(v, N_LEVELS)


__all__ = ["N_ENV_ACTIONS", "decode_action", "encode_action"]
