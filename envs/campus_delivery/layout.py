"""Static tables of one campus, computed once: cell kinds, moves, obstacle numbering, situations.

A *situation* is what a robot can be in: a plain cell, or a door / crosswalk cell with a heading and
a dynamic value (door state, traffic value). :class:`~envs.campus_delivery.world.World` and the
renderer only index these tables in their hot loops.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np

from multicas.campus import BLOCKED, DOOR_CLOSED, DOOR_OPEN, GLOBAL, KINDS, TOKEN_KIND, Campus
from multicas.types import CROSS, MOVE_DELTAS, N_ACTIONS, OPEN, WAIT, Pose

#: Cell kinds in the precomputed tables.
PLAIN, WALL, DOOR, CROSSWALK = 0, 1, 2, 3
NO_HEADING = -1
#: Door states as integers (index into ``("closed", "open")``).
DOOR_STATES: tuple[str, str] = (DOOR_CLOSED, DOOR_OPEN)


@dataclass(frozen=True, eq=False)
class Layout:
    """Static per-cell tables of one campus, computed once (the hot loop only indexes lists).

    Cells are numbered row-major (``cell = row * width + col``). A *situation* is what a robot can be
    in: a plain cell, or a door / crosswalk cell with a heading and a dynamic value; situations are
    numbered so that ``situation = base[cell] + heading * n_values + value`` at obstacles and
    ``base[cell]`` elsewhere.

    Attributes:
        campus: the campus.
        kind: per cell, PLAIN / WALL / DOOR / CROSSWALK.
        neighbour: per cell, the cell reached by each move (north, east, south, west), -1 if blocked.
        door_index: per cell, the door number or -1.
        crosswalk_index: per cell, the crosswalk number or -1.
        door_cells: cell of each door (row-major order).
        crosswalk_cells: cell of each crosswalk (row-major order).
        traffic_values: the crosswalk traffic values.
        traffic_cumulative: per current traffic value, the cumulative next-value probabilities.
        traffic_entry_cumulative: cumulative initial traffic distribution.
        situation_base: per cell, its first situation number (-1 for walls).
        situations: per situation, (cell, heading, dynamic value index) (-1, -1 on plain cells).
        offices: office letter -> cell.
    """

    campus: Campus
    kind: tuple[int, ...]
    neighbour: tuple[tuple[int, int, int, int], ...]
    door_index: tuple[int, ...]
    crosswalk_index: tuple[int, ...]
    door_cells: tuple[int, ...]
    crosswalk_cells: tuple[int, ...]
    traffic_values: tuple[str, ...]
    traffic_cumulative: tuple[tuple[float, ...], ...]
    traffic_entry_cumulative: tuple[float, ...]
    situation_base: tuple[int, ...]
    situations: tuple[tuple[int, int, int], ...]
    offices: Mapping[str, int]

    def __getstate__(self) -> dict[str, Any]:
        """Pickle support: ``offices`` travels as a dict, since pickle rejects a MappingProxyType."""
        return {**self.__dict__, "offices": dict(self.offices)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state, offices=MappingProxyType(state["offices"]))

    @property
    def width(self) -> int:
        """Grid columns."""
        return self.campus.width

    @property
    def height(self) -> int:
        """Grid rows."""
        return self.campus.height

    @property
    def n_situations(self) -> int:
        """Number of situations."""
        return len(self.situations)

    def cell(self, row: int, col: int) -> int:
        """The cell number of (row, col)."""
        return row * self.campus.width + col

    def row_col(self, cell: int) -> tuple[int, int]:
        """(row, col) of a cell number."""
        return divmod(cell, self.campus.width)

    def situation_pose(self, situation: int) -> Pose:
        """The pose (row, col, heading or -1, dynamic value or "") of a situation."""
        cell, heading, value = self.situations[situation]
        row, col = self.row_col(cell)
        kind = self.kind[cell]
        if kind == DOOR:
            return (row, col, heading, DOOR_STATES[value])
        if kind == CROSSWALK:
            return (row, col, heading, self.traffic_values[value])
        return (row, col, NO_HEADING, "")

    def situation_kind(self, situation: int) -> str | None:
        """ "door", "crosswalk" or None for the situation's cell."""
        kind = self.kind[self.situations[situation][0]]
        return "door" if kind == DOOR else "crosswalk" if kind == CROSSWALK else None

    def meaningful_actions(self, situation: int) -> tuple[bool, ...]:
        """Per domain action: does it do something physically in this situation?

        Moves that hit a wall, the grid edge, a closed door's or a crosswalk's blocked heading are
        not meaningful; ``open`` only at a closed door; ``cross`` only at a crosswalk; ``wait`` always.
        """
        cell, heading, value = self.situations[situation]
        kind = self.kind[cell]
        ok = [False] * N_ACTIONS
        for a in range(4):
            blocked = a == heading and (kind == CROSSWALK or (kind == DOOR and value == 0))
            ok[a] = self.neighbour[cell][a] >= 0 and not blocked
        ok[OPEN] = kind == DOOR and value == 0
        ok[CROSS] = kind == CROSSWALK
        ok[WAIT] = True
        return tuple(ok)


def build_layout(campus: Campus) -> Layout:
    """Precompute the static tables of ``campus``."""
    height, width = campus.height, campus.width
    kind: list[int] = []
    for r in range(height):
        for c in range(width):
            token = campus.grid[r][c]
            if token == BLOCKED:
                kind.append(WALL)
            elif TOKEN_KIND.get(token) == "door":
                kind.append(DOOR)
            elif TOKEN_KIND.get(token) == "crosswalk":
                kind.append(CROSSWALK)
            else:
                kind.append(PLAIN)
    neighbour: list[tuple[int, int, int, int]] = []
    for r in range(height):
        for c in range(width):
            targets = []
            for dr, dc in MOVE_DELTAS:
                rr, cc = r + dr, c + dc
                ok = 0 <= rr < height and 0 <= cc < width and kind[rr * width + cc] != WALL
                targets.append(rr * width + cc if ok else -1)
            neighbour.append((targets[0], targets[1], targets[2], targets[3]))
    n_cells = height * width
    door_cells = tuple(i for i in range(n_cells) if kind[i] == DOOR)
    crosswalk_cells = tuple(i for i in range(n_cells) if kind[i] == CROSSWALK)
    door_index = [-1] * n_cells
    for d, cell in enumerate(door_cells):
        door_index[cell] = d
    crosswalk_index = [-1] * n_cells
    for k, cell in enumerate(crosswalk_cells):
        crosswalk_index[cell] = k
    traffic_values = tuple(campus.features["crosswalk"]["traffic"])
    n_traffic = len(traffic_values)
    base = [-1] * n_cells
    situations: list[tuple[int, int, int]] = []
    for cell in range(n_cells):
        if kind[cell] == WALL:
            continue
        base[cell] = len(situations)
        if kind[cell] == PLAIN:
            situations.append((cell, NO_HEADING, -1))
        else:
            n_values = 2 if kind[cell] == DOOR else n_traffic
            situations.extend((cell, h, v) for h in range(4) for v in range(n_values))
    matrix = np.asarray(campus.traffic_matrix, dtype=float)
    cumulative = tuple(tuple(float(x) for x in np.cumsum(row)) for row in matrix)
    entry = tuple(float(x) for x in np.cumsum(np.asarray(campus.traffic_entry, dtype=float)))
    offices = {letter: rc[0] * width + rc[1] for letter, rc in campus.offices.items()}
    return Layout(
        campus=campus,
        kind=tuple(kind),
        neighbour=tuple(neighbour),
        door_index=tuple(door_index),
        crosswalk_index=tuple(crosswalk_index),
        door_cells=door_cells,
        crosswalk_cells=crosswalk_cells,
        traffic_values=traffic_values,
        traffic_cumulative=cumulative,
        traffic_entry_cumulative=entry,
        situation_base=tuple(base),
        situations=tuple(situations),
        offices=MappingProxyType(offices),
    )


def complete_feature_columns(campus: Campus) -> tuple[tuple[str, str], ...]:
    """The observation's feature columns: (kind, feature) for door, crosswalk, then global features."""
    return tuple((kind, f) for kind in (*KINDS, GLOBAL) for f in campus.features.get(kind, {}))


__all__ = [
    "CROSSWALK",
    "DOOR",
    "DOOR_STATES",
    "NO_HEADING",
    "PLAIN",
    "WALL",
    "Layout",
    "build_layout",
    "complete_feature_columns",
]
