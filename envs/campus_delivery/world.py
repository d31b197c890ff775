"""The shared campus world: robots, doors and crosswalk traffic, as a plain simulation.

No Gymnasium or PettingZoo here: :class:`World` takes a :class:`numpy.random.Generator` and plain
integers, and the PettingZoo adapter (:mod:`envs.campus_delivery.env`) wraps it.

Movement follows the robot model of :mod:`multicas.domain` exactly: moves are deterministic, a move
into a blocked cell or off the grid is a no-op, the heading is the direction of motion when a robot
enters a door or crosswalk cell, a closed door or a crosswalk blocks the move in the heading until
``open`` / ``cross``, ``cross`` moves to the cell beyond the crosswalk in the heading, ``open`` at a
closed door opens it, ``wait`` does nothing, and every other inapplicable action is a no-op.

The world is richer than each robot's model:

- **Doors are shared.** A door opened by one robot is open for every robot. It stays open while a
  robot is in its cell and for ``door_hold_steps`` further steps after the cell empties, then closes
  (``door_hold_steps = 0``: it closes at the end of the step its last robot leaves).
- **Traffic is one process per crosswalk.** Each crosswalk's traffic starts from the campus's entry
  distribution at reset and moves every env step by the campus's traffic matrix (row = current
  value), whether or not a robot is there; every robot there sees the same value.
- **Congestion.** A door or crosswalk cell holds at most one robot; robots act in index order, and a
  move (or cross) into an occupied door / crosswalk cell is a no-op that step. Offices and free cells
  hold any number of robots.
- **Global features** (time of day, ...) are drawn uniformly once per episode, the same for everyone.

Random draws at reset, in this order: global features (campus order), then the initial traffic of
each crosswalk (row-major order). Each step then draws one uniform number per crosswalk.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from envs.campus_delivery.layout import CROSSWALK, DOOR, DOOR_STATES, NO_HEADING, Layout
from multicas.campus import DYNAMIC_FEATURE
from multicas.errors import ConfigError
from multicas.types import CROSS, OPEN, Pose


def _draw(cumulative: Sequence[float], u: float) -> int:
    """Index of the first cumulative probability above ``u`` (the last one if rounding leaves a gap)."""
    for j, p in enumerate(cumulative):
        if u < p:
            return j
    return len(cumulative) - 1


class World:
    """The campus with ``n_robots`` robots, their doors and the traffic, one step at a time.

    Use: :meth:`reset` with a generator, starts and goals; then per env step call :meth:`act` once
    for each robot that acts (in robot order), then :meth:`end_step` once.

    Args:
        layout: the campus tables (:func:`build_layout`).
        n_robots: number of robots (>= 1).
        door_hold_steps: steps a door stays open after its cell empties (>= 0).
    """

    def __init__(self, layout: Layout, n_robots: int, door_hold_steps: int) -> None:
        if n_robots < 1:
            raise ConfigError(f"n_robots must be >= 1, got {n_robots}")
        if door_hold_steps < 0:
            raise ConfigError(f"door_hold_steps must be >= 0, got {door_hold_steps}")
        self.layout = layout
        self.campus = layout.campus
        self.n_robots = n_robots
        self.door_hold_steps = door_hold_steps
        n_cells = len(layout.kind)
        self.cell: list[int] = [0] * n_robots
        self.heading: list[int] = [NO_HEADING] * n_robots
        self.start: list[int] = [0] * n_robots
        self.goal: list[int] = [0] * n_robots
        self.occupant: list[int] = [-1] * n_cells
        self.door_open: list[bool] = [False] * len(layout.door_cells)
        self.door_timer: list[int] = [0] * len(layout.door_cells)
        self._open_doors: set[int] = set()
        self.traffic: list[int] = [0] * len(layout.crosswalk_cells)
        self.globals: dict[str, str] = {}
        self.steps = 0
        self._features: list[dict[str, str] | None] = [None] * layout.n_situations
        # Static part of each situation's complete features (obstacle's fixed values + dynamic value).
        self._static_features = [self._situation_features(s) for s in range(layout.n_situations)]

    def _situation_features(self, situation: int) -> dict[str, str]:
        layout = self.layout
        cell, _, value = layout.situations[situation]
        kind = layout.kind[cell]
        if kind not in (DOOR, CROSSWALK):
            return {}
        name = "door" if kind == DOOR else "crosswalk"
        fixed = self.campus.obstacles[layout.row_col(cell)].features
        dyn = DYNAMIC_FEATURE[name]
        dyn_value = DOOR_STATES[value] if kind == DOOR else layout.traffic_values[value]
        return {f: (dyn_value if f == dyn else fixed[f]) for f in self.campus.features[name]}

    # -- episode -----------------------------------------------------------------------------------

    def reset(self, rng: np.random.Generator, starts: Sequence[int], goals: Sequence[int]) -> None:
        """Start an episode: robots at ``starts`` (cells), draw global features and initial traffic."""
        if len(starts) != self.n_robots or len(goals) != self.n_robots:
            raise ConfigError(f"expected {self.n_robots} starts and goals, got {len(starts)} and {len(goals)}")
        layout = self.layout
        self.cell = list(starts)
        self.start = list(starts)
        self.goal = list(goals)
        self.heading = [NO_HEADING] * self.n_robots
        self.occupant = [-1] * len(layout.kind)
        for i, cell in enumerate(self.cell):
            if layout.kind[cell] in (DOOR, CROSSWALK):
                if self.occupant[cell] >= 0:
                    raise ConfigError(f"two robots cannot start on the obstacle cell {layout.row_col(cell)}")
                self.occupant[cell] = i
        self.door_open = [False] * len(layout.door_cells)
        self.door_timer = [0] * len(layout.door_cells)
        self._open_doors = set()
        self.globals = {}
        for feature, values in self.campus.global_features.items():
            self.globals[feature] = values[int(rng.integers(len(values)))]
        entry = layout.traffic_entry_cumulative
        self.traffic = [_draw(entry, u) for u in rng.random(len(layout.crosswalk_cells)).tolist()]
        self.steps = 0
        self._features = [None] * layout.n_situations

    # -- queries -----------------------------------------------------------------------------------

    def situation(self, robot: int) -> int:
        """The situation number of ``robot`` now."""
        cell = self.cell[robot]
        layout = self.layout
        kind = layout.kind[cell]
        if kind == DOOR:
            return layout.situation_base[cell] + self.heading[robot] * 2 + self.door_open[layout.door_index[cell]]
        if kind == CROSSWALK:
            n = len(layout.traffic_values)
            return layout.situation_base[cell] + self.heading[robot] * n + self.traffic[layout.crosswalk_index[cell]]
        return layout.situation_base[cell]

    def situation_features(self, situation: int) -> dict[str, str]:
        """The complete feature values sensed in ``situation`` this episode (globals included).

        The dict is cached for the episode: callers that hand it out must copy it.
        """
        cached = self._features[situation]
        if cached is None:
            cached = {**self._static_features[situation], **self.globals}
            self._features[situation] = cached
        return cached

    def features(self, robot: int) -> dict[str, str]:
        """A fresh dict of the complete feature values ``robot`` senses now."""
        return dict(self.situation_features(self.situation(robot)))

    def pose(self, robot: int) -> Pose:
        """(row, col, heading or -1, dynamic value or "") of ``robot``."""
        return self.layout.situation_pose(self.situation(robot))

    def at_goal(self, robot: int) -> bool:
        """Is ``robot`` on its goal cell?"""
        return self.cell[robot] == self.goal[robot]

    def door_state(self, row: int, col: int) -> str:
        """ "open" or "closed" for the door at (row, col)."""
        d = self.layout.door_index[self.layout.cell(row, col)]
        if d < 0:
            raise ConfigError(f"no door at ({row}, {col})")
        return DOOR_STATES[self.door_open[d]]

    def traffic_at(self, row: int, col: int) -> str:
        """The current traffic value of the crosswalk at (row, col)."""
        k = self.layout.crosswalk_index[self.layout.cell(row, col)]
        if k < 0:
            raise ConfigError(f"no crosswalk at ({row}, {col})")
        return self.layout.traffic_values[self.traffic[k]]

    # -- dynamics ----------------------------------------------------------------------------------

    def act(self, robot: int, action: int) -> None:
        """Apply domain action ``action`` (index into ACTIONS) of ``robot``; inapplicable ones are no-ops."""
        layout = self.layout
        cell = self.cell[robot]
        kind = layout.kind[cell]
        heading = self.heading[robot]
        if action < 4:
            if action == heading and (
                kind == CROSSWALK or (kind == DOOR and not self.door_open[layout.door_index[cell]])
            ):
                return
            target = layout.neighbour[cell][action]
            if target >= 0:
                self._enter(robot, cell, target, action)
        elif action == OPEN:
            if kind == DOOR:
                d = layout.door_index[cell]
                if not self.door_open[d]:
                    self.door_open[d] = True
                    self.door_timer[d] = self.door_hold_steps
                    self._open_doors.add(d)
        elif action == CROSS and kind == CROSSWALK:
            target = layout.neighbour[cell][heading]
            if target >= 0:
                self._enter(robot, cell, target, heading)
        # WAIT and anything else: nothing happens to the robot.

    def _enter(self, robot: int, cell: int, target: int, heading: int) -> None:
        layout = self.layout
        target_kind = layout.kind[target]
        if target_kind in (DOOR, CROSSWALK):
            if self.occupant[target] >= 0:
                return  # congestion: wait this step
            self.occupant[target] = robot
            self.heading[robot] = heading
        else:
            self.heading[robot] = NO_HEADING
        if self.occupant[cell] == robot:
            self.occupant[cell] = -1
        self.cell[robot] = target

    def end_step(self, rng: np.random.Generator) -> None:
        """Close the step: doors count down (and close) and every crosswalk's traffic moves once."""
        if self._open_doors:
            door_cells = self.layout.door_cells
            for d in tuple(self._open_doors):
                if self.occupant[door_cells[d]] >= 0:
                    self.door_timer[d] = self.door_hold_steps
                elif self.door_timer[d] <= 0:
                    self.door_open[d] = False
                    self._open_doors.discard(d)
                else:
                    self.door_timer[d] -= 1
        if self.traffic:
            cumulative = self.layout.traffic_cumulative
            traffic = self.traffic
            for k, u in enumerate(rng.random(len(traffic)).tolist()):
                traffic[k] = _draw(cumulative[traffic[k]], u)
        self.steps += 1

    def snapshot(self) -> WorldSnapshot:
        """An immutable copy of what a renderer needs."""
        layout = self.layout
        return WorldSnapshot(
            robots=tuple(self.pose(i) for i in range(self.n_robots)),
            goals=tuple(layout.row_col(g) for g in self.goal),
            doors={layout.row_col(c): DOOR_STATES[self.door_open[d]] for d, c in enumerate(layout.door_cells)},
            traffic={
                layout.row_col(c): layout.traffic_values[self.traffic[k]] for k, c in enumerate(layout.crosswalk_cells)
            },
            globals=dict(self.globals),
            steps=self.steps,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldSnapshot:
    """What the world looks like at one moment (for rendering and logging).

    Attributes:
        robots: the pose of each robot (row, col, heading or -1, dynamic value or "").
        goals: each robot's goal (row, col).
        doors: (row, col) -> "open" / "closed".
        traffic: (row, col) -> the crosswalk's traffic value.
        globals: the episode's global feature values.
        steps: env steps taken in the episode.
    """

    robots: tuple[Pose, ...]
    goals: tuple[tuple[int, int], ...]
    doors: Mapping[tuple[int, int], str]
    traffic: Mapping[tuple[int, int], str]
    globals: Mapping[str, str]
    steps: int


__all__ = ["World", "WorldSnapshot"]
