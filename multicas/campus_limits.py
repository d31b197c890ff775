"""Limits, whole-grid checks and value checks of campus files (the loader in :mod:`multicas.campus` applies them).

The limits keep the models a run builds within memory and time: the complete model has about
``4 x cells x combinations of global values`` states, and a 600 x 600 grid took 76 s and 3.2 GB
before the first episode.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from multicas.errors import ConfigError

BLOCKED = "X"
OFFICE_LETTERS = frozenset("abcdefghijklmnopqrstuvwxyz")

MAX_FILE_BYTES = 1_000_000
MAX_GRID_SIDE = 200
MAX_GRID_CELLS = 10_000
#: grid cells x combinations of global feature values (the complete model's states grow with it).
MAX_CELL_CONTEXTS = 40_000
MAX_FEATURES_PER_KIND = 16
MAX_VALUES = 32
MAX_NAME_LENGTH = 64
MAX_DOOR_HOLD_STEPS = 1_000


def check_reachable(
    source: str, grid: tuple[tuple[str, ...], ...], lines: tuple[int, ...], offices: Mapping[str, tuple[int, int]]
) -> None:
    """Every office must be reachable from every other (through free cells, doors and crosswalks)."""
    first, start = next(iter(offices.items()))
    seen = {start}
    frontier = [start]
    while frontier:
        r, c = frontier.pop()
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < len(grid) and 0 <= nc < len(grid[0]) and (nr, nc) not in seen and grid[nr][nc] != BLOCKED:
                seen.add((nr, nc))
                frontier.append((nr, nc))
    for letter, (r, c) in offices.items():
        if (r, c) not in seen:
            where = f"{source}: grid line {lines[r]}"
            raise ConfigError(f"{where}: office {letter!r} at [{r}, {c}] cannot be reached from office {first!r}")


def has_bool(value: object) -> bool:
    """Whether ``value`` is a boolean or a (nested) list holding one (TOML true/false where numbers belong)."""
    if isinstance(value, bool):
        return True
    return isinstance(value, list) and any(has_bool(v) for v in value)


def probability_array(source: str, where: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a read-only array of ``shape`` whose rows are probabilities (each summing to 1).

    Raises:
        ConfigError: naming ``source`` and ``where``, for anything else.
    """
    if has_bool(value):
        raise ConfigError(f"{source}: {where}: expected numbers, not true/false")
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: {where}: expected numbers") from err
    if array.shape != shape:
        raise ConfigError(f"{source}: {where}: expected shape {shape}, got {array.shape}")
    if not np.isfinite(array).all() or (array < 0).any() or not np.allclose(array.sum(axis=-1), 1.0, atol=1e-9):
        raise ConfigError(f"{source}: {where}: each row must be probabilities summing to 1")
    array.setflags(write=False)
    return array
