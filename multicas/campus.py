"""Campus files: the map, the complete feature space and the features each robot starts with.

A campus file is TOML::

    name = "tiny"
    grid = '''
    a . D . b
    . X C X .
    '''
    [features.door]            # the complete feature space of each obstacle kind
    region = ["b1"]
    state = ["closed", "open"] # dynamic: the door itself (reserved name)
    [features.crosswalk]
    region = ["r1"]
    traffic = ["empty", "light", "busy"]   # dynamic: evolves under ``wait`` (reserved name)
    [features.global]          # optional, drawn once per episode, seen everywhere
    time_of_day = ["morning", "afternoon"]
    [active]                   # what every robot's CAS starts with
    door = ["region", "state"]
    crosswalk = ["region", "traffic"]
    [[obstacle]]               # fixed feature values of each C / D cell
    at = [0, 2]
    region = "b1"

Grid tokens: ``.`` free, ``X`` blocked, ``C`` crosswalk, ``D`` door, a lower-case letter an office.
The two dynamic features (door ``state``, crosswalk ``traffic``) are part of the physics, so they must
be declared and active; every other feature is data and may or may not matter to anyone.

Errors are :class:`~multicas.errors.ConfigError` with the message ``file: key or line: reason``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from multicas.campus_limits import (
    MAX_CELL_CONTEXTS,
    MAX_DOOR_HOLD_STEPS,
    MAX_FEATURES_PER_KIND,
    MAX_GRID_CELLS,
    MAX_GRID_SIDE,
    OFFICE_LETTERS,
    check_keys,
    check_name,
    check_reachable,
    fail,
    probability_array,
    string_list,
)
from multicas.toml_files import read_toml

#: Obstacle kinds, their grid token and the reserved name of their dynamic feature.
KIND_TOKEN: dict[str, str] = {"door": "D", "crosswalk": "C"}
TOKEN_KIND: dict[str, str] = {token: kind for kind, token in KIND_TOKEN.items()}
DYNAMIC_FEATURE: dict[str, str] = {"door": "state", "crosswalk": "traffic"}
DOOR_CLOSED, DOOR_OPEN = "closed", "open"
GLOBAL = "global"
KINDS: tuple[str, ...] = ("door", "crosswalk")
FREE, BLOCKED = ".", "X"

#: The default traffic process under ``wait`` (rows: the current value empty, light, busy; pyCAS's values).
DEFAULT_TRAFFIC_MATRIX = ((0.75, 0.25, 0.0), (0.25, 0.5, 0.25), (0.0, 0.25, 0.75))

BUILTIN_CAMPUSES: tuple[str, ...] = ("small", "large", "reference")


@dataclass(frozen=True, slots=True)
class Obstacle:
    """One door or crosswalk cell and its fixed (non-dynamic) feature values."""

    kind: str
    at: tuple[int, int]
    features: Mapping[str, str]

    def __reduce__(self) -> tuple[Callable[..., Obstacle], tuple[object, ...]]:
        """Pickle support: a read-only ``features`` mapping unpickles read-only again."""
        return (Obstacle, (self.kind, self.at, _pickle_form(self.features)))


@dataclass(frozen=True, slots=True, kw_only=True)
class Campus:
    """A validated campus: grid, complete feature space, initial active features, obstacles."""

    name: str
    source: str
    grid: tuple[tuple[str, ...], ...]
    #: kind ("door", "crosswalk", "global") -> feature -> its values, in file order.
    features: Mapping[str, Mapping[str, tuple[str, ...]]]
    #: kind -> the features every robot's CAS starts with.
    active: Mapping[str, tuple[str, ...]]
    obstacles: Mapping[tuple[int, int], Obstacle]
    offices: Mapping[str, tuple[int, int]]
    traffic_matrix: np.ndarray
    traffic_entry: np.ndarray
    door_hold_steps: int = 3
    description: str = ""
    attribution: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def height(self) -> int:
        """Number of grid rows."""
        return len(self.grid)

    @property
    def width(self) -> int:
        """Number of grid columns."""
        return len(self.grid[0])

    def token(self, row: int, col: int) -> str:
        """The grid token at (row, col); outside the grid counts as blocked."""
        if 0 <= row < self.height and 0 <= col < self.width:
            return self.grid[row][col]
        return BLOCKED

    def kind_features(self, kind: str) -> tuple[str, ...]:
        """Every feature a robot senses at an obstacle of ``kind``: the kind's own, then the global ones."""
        return (*self.features[kind], *self.features.get(GLOBAL, {}))

    def feature_values(self, kind: str, feature: str) -> tuple[str, ...]:
        """The values of ``feature`` as seen at an obstacle of ``kind`` (kind features shadow globals)."""
        if feature in self.features[kind]:
            return self.features[kind][feature]
        return self.features[GLOBAL][feature]

    def active_features(self, kind: str) -> tuple[str, ...]:
        """The initially active features at an obstacle of ``kind``, globals included."""
        return (*self.active[kind], *self.active.get(GLOBAL, ()))

    @property
    def global_features(self) -> Mapping[str, tuple[str, ...]]:
        """The global features and their values (empty mapping when there are none)."""
        return self.features.get(GLOBAL, MappingProxyType({}))

    def __reduce__(self) -> tuple[Callable[[dict[str, Any]], Campus], tuple[dict[str, Any]]]:
        """Pickle support: the copy is as immutable as the original.

        Its read-only mappings (``MappingProxyType``, which cannot be pickled itself) and read-only
        arrays unpickle read-only again.
        """
        values: dict[str, object] = {
            "name": self.name,
            "source": self.source,
            "grid": self.grid,
            "features": self.features,
            "active": self.active,
            "obstacles": self.obstacles,
            "offices": self.offices,
            "traffic_matrix": self.traffic_matrix,
            "traffic_entry": self.traffic_entry,
            "door_hold_steps": self.door_hold_steps,
            "description": self.description,
            "attribution": self.attribution,
            "extra": self.extra,
        }
        return (_unpickle_campus, ({key: _pickle_form(value) for key, value in values.items()},))


def _unpickle_campus(values: dict[str, Any]) -> Campus:
    return Campus(**values)


class _ReadOnly:
    """Stands in for a read-only mapping or array in a pickle and unpickles as a read-only one again.

    ``pickle`` rejects a ``MappingProxyType``, and numpy unpickles every array writeable.
    """

    __slots__ = ("value",)

    def __init__(self, value: MappingProxyType[Any, Any] | np.ndarray) -> None:
        self.value = value

    def __reduce__(self) -> tuple[Callable[..., object], tuple[object]]:
        if isinstance(self.value, np.ndarray):
            return (_read_only_array, (self.value,))
        return (_read_only_mapping, ({key: _pickle_form(v) for key, v in self.value.items()},))


def _pickle_form(value: object) -> object:
    """``value``, or a :class:`_ReadOnly` stand-in if it is a read-only mapping or array."""
    if isinstance(value, MappingProxyType) or (isinstance(value, np.ndarray) and not value.flags.writeable):
        return _ReadOnly(value)
    return value


def _read_only_mapping(items: dict[Any, Any]) -> MappingProxyType[Any, Any]:
    return MappingProxyType(items)


def _read_only_array(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _parse_grid(source: str, text: object) -> tuple[tuple[tuple[str, ...], ...], tuple[int, ...]]:
    """The grid rows and, for each row, its line number in the grid text (blank lines are skipped)."""
    if not isinstance(text, str):
        raise fail(source, "grid", "expected a multi-line string")
    rows: list[tuple[str, ...]] = []
    line_numbers: list[int] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        tokens = tuple(line.split())
        if not tokens:
            continue
        for token in tokens:
            if token not in (FREE, BLOCKED, *TOKEN_KIND) and token not in OFFICE_LETTERS:
                raise fail(
                    source, f"grid line {line_no}", f"unknown token {token!r} (use . X C D or an office letter a-z)"
                )
        if len(tokens) > MAX_GRID_SIDE or len(rows) >= MAX_GRID_SIDE:
            raise fail(source, f"grid line {line_no}", f"the grid is larger than {MAX_GRID_SIDE} cells on a side")
        if rows and len(tokens) != len(rows[0]):
            raise fail(source, f"grid line {line_no}", f"ragged grid: {len(tokens)} cells, expected {len(rows[0])}")
        rows.append(tokens)
        line_numbers.append(line_no)
    if not rows:
        raise fail(source, "grid", "the grid is empty")
    if len(rows) * len(rows[0]) > MAX_GRID_CELLS:
        raise fail(source, "grid", f"{len(rows)} x {len(rows[0])} cells is more than {MAX_GRID_CELLS}")
    return tuple(rows), tuple(line_numbers)


def parse_campus(data: Mapping[str, Any], source: str) -> Campus:
    """Validate a parsed campus TOML document and build a :class:`Campus`.

    Raises:
        ConfigError: naming the file, the key or grid line, and the reason.
    """
    if not isinstance(data, Mapping):
        raise fail(source, "top level", "expected a table")
    check_keys(
        source,
        "top level",
        data,
        {"name", "description", "attribution", "grid", "features", "active", "obstacle", "dynamics"},
    )
    grid, grid_lines = _parse_grid(source, data.get("grid"))
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise fail(source, "name", "expected a string")

    raw_features = data.get("features")
    if not isinstance(raw_features, dict):
        raise fail(source, "features", "missing table [features.door] / [features.crosswalk]")
    check_keys(source, "features", raw_features, {*KINDS, GLOBAL})
    features: dict[str, dict[str, tuple[str, ...]]] = {}
    for kind in (*KINDS, GLOBAL):
        table = raw_features.get(kind, {})
        if not isinstance(table, dict):
            raise fail(source, f"features.{kind}", "expected a table")
        if len(table) > MAX_FEATURES_PER_KIND:
            raise fail(source, f"features.{kind}", f"more than {MAX_FEATURES_PER_KIND} features")
        for feat in table:
            check_name(source, f"features.{kind}", feat)
        features[kind] = {
            feat: string_list(source, f"features.{kind}.{feat}", values, allow_empty=False)
            for feat, values in table.items()
        }
    for kind, dyn in DYNAMIC_FEATURE.items():
        if dyn not in features[kind]:
            raise fail(source, f"features.{kind}", f"the dynamic feature {dyn!r} must be declared")
    if set(features["door"]["state"]) != {DOOR_CLOSED, DOOR_OPEN}:
        raise fail(source, "features.door.state", 'must be exactly ["closed", "open"]')
    for kind in KINDS:
        clash = sorted(set(features[kind]) & set(features[GLOBAL]))
        if clash:
            raise fail(source, f"features.global.{clash[0]}", f"also declared for {kind}s")

    raw_active = data.get("active")
    if not isinstance(raw_active, dict):
        raise fail(source, "active", "missing table [active]")
    check_keys(source, "active", raw_active, {*KINDS, GLOBAL})
    active: dict[str, tuple[str, ...]] = {}
    for kind in (*KINDS, GLOBAL):
        names = string_list(source, f"active.{kind}", raw_active.get(kind, []))
        for feat in names:
            if feat not in features[kind]:
                raise fail(source, f"active.{kind}", f"unknown feature {feat!r}")
        active[kind] = names
    for kind, dyn in DYNAMIC_FEATURE.items():
        if dyn not in active[kind]:
            raise fail(source, f"active.{kind}", f"the dynamic feature {dyn!r} must be active")

    obstacles: dict[tuple[int, int], Obstacle] = {}
    raw_obstacles = data.get("obstacle", [])
    if not isinstance(raw_obstacles, list):
        raise fail(source, "obstacle", "expected an array of tables [[obstacle]]")
    for i, entry in enumerate(raw_obstacles):
        where = f"obstacle[{i}]"
        if not isinstance(entry, dict) or "at" not in entry:
            raise fail(source, where, "needs at = [row, col]")
        at = entry["at"]
        if not (isinstance(at, list) and len(at) == 2 and all(type(v) is int for v in at)):
            raise fail(source, f"{where}.at", "expected [row, col] (two integers)")
        row, col = at
        where = f"obstacle at [{row}, {col}]"
        if not (0 <= row < len(grid) and 0 <= col < len(grid[0])):
            raise fail(source, where, "outside the grid")
        token = grid[row][col]
        if token not in TOKEN_KIND:
            raise fail(source, where, f"cell is {token!r}, not a C or D cell")
        if (row, col) in obstacles:
            raise fail(source, where, "given twice")
        kind = TOKEN_KIND[token]
        fixed = {f: v for f, v in features[kind].items() if f != DYNAMIC_FEATURE[kind]}
        values: dict[str, str] = {}
        for feat, value in entry.items():
            if feat == "at":
                continue
            if feat not in fixed:
                raise fail(source, f"{where}.{feat}", f"unknown {kind} feature {feat!r}")
            if value not in fixed[feat]:
                raise fail(source, f"{where}.{feat}", f"unknown value {value!r} (allowed: {list(fixed[feat])})")
            values[feat] = value
        missing = sorted(set(fixed) - set(values))
        if missing:
            raise fail(source, where, f"missing value for {missing[0]!r}")
        obstacles[(row, col)] = Obstacle(kind=kind, at=(row, col), features=MappingProxyType(values))
    for r, line in enumerate(grid):
        for c, token in enumerate(line):
            if token in TOKEN_KIND and (r, c) not in obstacles:
                raise fail(
                    source, f"grid line {grid_lines[r]}", f"{token} cell at [{r}, {c}] has no [[obstacle]] entry"
                )

    offices: dict[str, tuple[int, int]] = {}
    for r, line in enumerate(grid):
        for c, token in enumerate(line):
            if len(token) == 1 and token.islower():
                if token in offices:
                    raise fail(source, f"grid line {grid_lines[r]}", f"office {token!r} appears twice")
                offices[token] = (r, c)
    if len(offices) < 2:
        raise fail(source, "grid", "needs at least two offices (lower-case letters) for start and goal")
    check_reachable(source, grid, grid_lines, offices)
    contexts = int(np.prod([len(v) for v in features[GLOBAL].values()])) if features[GLOBAL] else 1
    if len(grid) * len(grid[0]) * contexts > MAX_CELL_CONTEXTS:
        raise fail(
            source,
            "features.global",
            f"{len(grid) * len(grid[0])} cells x {contexts} combinations of global values is more than "
            f"{MAX_CELL_CONTEXTS}",
        )

    dynamics = data.get("dynamics", {})
    if not isinstance(dynamics, dict):
        raise fail(source, "dynamics", "expected a table")
    check_keys(source, "dynamics", dynamics, {"traffic_matrix", "traffic_entry", "door_hold_steps"})
    n_traffic = len(features["crosswalk"]["traffic"])
    if "traffic_matrix" in dynamics:
        matrix = probability_array(source, "dynamics.traffic_matrix", dynamics["traffic_matrix"], (n_traffic,) * 2)
    elif n_traffic == 3:
        matrix = np.array(DEFAULT_TRAFFIC_MATRIX)
    else:
        raise fail(source, "dynamics.traffic_matrix", f"needed for {n_traffic} traffic values")
    default_entry = [1.0 / n_traffic] * n_traffic
    entry_dist = probability_array(
        source, "dynamics.traffic_entry", dynamics.get("traffic_entry", default_entry), (n_traffic,)
    )
    hold = dynamics.get("door_hold_steps", 3)
    if not isinstance(hold, int) or isinstance(hold, bool) or not 0 <= hold <= MAX_DOOR_HOLD_STEPS:
        raise fail(source, "dynamics.door_hold_steps", f"expected an integer in 0..{MAX_DOOR_HOLD_STEPS}")

    for key in ("description", "attribution"):
        if not isinstance(data.get(key, ""), str):
            raise fail(source, key, "expected a string")
    return Campus(
        name=name,
        source=source,
        grid=grid,
        features=MappingProxyType({k: MappingProxyType(v) for k, v in features.items()}),
        active=MappingProxyType(active),
        obstacles=MappingProxyType(obstacles),
        offices=MappingProxyType(offices),
        traffic_matrix=matrix,
        traffic_entry=entry_dist,
        door_hold_steps=hold,
        description=data.get("description", ""),
        attribution=data.get("attribution", ""),
    )


def load_campus(name_or_path: str | Path) -> Campus:
    """Load a built-in campus (``small``, ``large``, ``reference``) or a campus TOML file.

    Raises:
        ConfigError: for an unknown name, an unreadable file or an invalid campus.
    """
    data, source = read_toml(
        name_or_path, package="multicas", folder=("data", "campuses"), builtins=BUILTIN_CAMPUSES, what="campus"
    )
    return parse_campus(data, source)
