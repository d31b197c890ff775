"""The validated arguments of the campus delivery env."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from multicas.autonomy import CostModel
from multicas.campus import Campus, load_campus
from multicas.errors import ConfigError

ENV_NAME = "campus_delivery_v0"
RENDER_MODES = ("human", "ansi", "rgb_array")


def load_campus_argument(campus: str | Path | Campus) -> Campus:
    """The campus of the ``campus`` argument: a Campus as is, else loaded by name or path.

    Raises:
        ConfigError: for another type, an unknown name or an invalid file.
    """
    if isinstance(campus, Campus):
        return campus
    if not isinstance(campus, str | Path):
        raise ConfigError(f"campus must be a name, a path or a Campus, got {type(campus).__name__}")
    return load_campus(campus)


def _integer(key: str, value: object) -> int:
    """``value`` as an int; ConfigError unless it is an integer (numpy's included, bool not)."""
    if not isinstance(value, int | np.integer) or isinstance(value, bool):
        raise ConfigError(f"{ENV_NAME}: {key} must be an integer, got {value!r}")
    return int(value)


def check_max_cycles(value: object) -> int:
    """``max_cycles`` (env steps before truncation) as an int, checked to be an integer >= 1.

    Raises:
        ConfigError: for anything else.
    """
    cycles = _integer("max_cycles", value)
    if cycles < 1:
        raise ConfigError(f"{ENV_NAME}: max_cycles must be >= 1, got {cycles}")
    return cycles


@dataclass(frozen=True, slots=True, kw_only=True)
class EnvConfig:
    """The validated arguments of :class:`CampusDeliveryEnv` (see the env card for their meaning).

    ``max_cycles`` is not among them: the env's ``max_cycles`` attribute is its only copy, because
    PettingZoo's ``parallel_api_test`` sets that attribute.
    """

    campus: Campus
    n_robots: int = 4
    tasks: tuple[tuple[str, str], ...] | None = None
    render_mode: str | None = None
    door_hold_steps: int = 3
    costs: CostModel = field(default_factory=CostModel)
    run: str = ""
    cell_px: int = 16

    def __post_init__(self) -> None:
        name = self.campus.name
        for key, value in (
            ("n_robots", self.n_robots),
            ("door_hold_steps", self.door_hold_steps),
            ("cell_px", self.cell_px),
        ):
            _integer(key, value)
        if self.n_robots < 1:
            raise ConfigError(f"{ENV_NAME}: n_robots must be >= 1, got {self.n_robots}")
        n_offices = len(self.campus.offices)
        if self.n_robots > n_offices:
            raise ConfigError(
                f"{ENV_NAME}: {self.n_robots} robots but campus {name!r} has only {n_offices} offices "
                "(each robot needs its own start office)"
            )
        if self.door_hold_steps < 0:
            raise ConfigError(f"{ENV_NAME}: door_hold_steps must be >= 0, got {self.door_hold_steps}")
        if self.cell_px < 6:
            raise ConfigError(f"{ENV_NAME}: cell_px must be >= 6, got {self.cell_px}")
        if self.render_mode is not None and self.render_mode not in RENDER_MODES:
            raise ConfigError(
                f"{ENV_NAME}: unknown render_mode {self.render_mode!r} (allowed: {', '.join(RENDER_MODES)})"
            )
        if not isinstance(self.costs, CostModel):
            raise ConfigError(f"{ENV_NAME}: costs must be a multicas.autonomy.CostModel")
        if not isinstance(self.run, str):
            raise ConfigError(f"{ENV_NAME}: run must be a string, got {self.run!r}")
        if self.tasks is not None:
            check_tasks(self.campus, self.n_robots, self.tasks)


def check_tasks(campus: Campus, n_robots: int, tasks: object) -> tuple[tuple[str, str], ...]:
    """Validate fixed tasks: one (start office, goal office) pair of letters per robot.

    Raises:
        ConfigError: wrong number of tasks, unknown office letters, or a start equal to its goal.
    """
    if isinstance(tasks, str | bytes) or not isinstance(tasks, Sequence):
        raise ConfigError(f"{ENV_NAME}: tasks must be a list of (start, goal) office letters, got {tasks!r}")
    if len(tasks) != n_robots:
        raise ConfigError(f"{ENV_NAME}: {len(tasks)} tasks given for {n_robots} robots (need one per robot)")
    out: list[tuple[str, str]] = []
    known = ", ".join(campus.offices)
    for i, task in enumerate(tasks):
        if isinstance(task, str) or not isinstance(task, Sequence) or len(task) != 2:
            raise ConfigError(f"{ENV_NAME}: task {i} must be a (start, goal) pair, got {task!r}")
        start, goal = task
        for letter in (start, goal):
            if letter not in campus.offices:
                raise ConfigError(
                    f"{ENV_NAME}: task {i}: unknown office {letter!r} on campus {campus.name!r} (offices: {known})"
                )
        if start == goal:
            raise ConfigError(f"{ENV_NAME}: task {i}: start and goal are both office {start!r}")
        out.append((str(start), str(goal)))
    return tuple(out)


__all__ = ["ENV_NAME", "RENDER_MODES", "EnvConfig", "check_max_cycles", "check_tasks", "load_campus_argument"]
