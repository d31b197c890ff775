"""Tests of multicas.campus: a hand-written campus loads as written; broken files fail with one-line errors.

Every loader error must be a :class:`~multicas.errors.ConfigError` whose message is a single line of the
form ``file: key or line: reason``, naming the place of the problem.
"""

from __future__ import annotations

import copy
import dataclasses
import pickle
import re
from collections.abc import Callable
from pathlib import Path
from types import MappingProxyType

import numpy as np
import pytest
from campus_files import write_campus

from multicas.campus import BUILTIN_CAMPUSES, DEFAULT_TRAFFIC_MATRIX, Campus, load_campus
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.planning import solve
from multicas.ssp import SSP

#: A road (column 3) crossable at one crosswalk, an office behind a door on either side:
#: a -> door -> street -> crosswalk -> street -> door -> b takes 10 actions.
ROAD_CAMPUS = '''
name = "road"
description = "two offices on either side of a road"
grid = """
X a X X X X X
X D X X X X X
. . . C . . .
X X X X X D X
X X X X X b X
"""
[features.door]
region = ["b1", "b2"]
size = ["small", "large"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
visibility = ["low", "high"]
traffic = ["empty", "light", "busy"]
[features.global]
time_of_day = ["morning", "afternoon"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
global = []
[[obstacle]]
at = [1, 1]
region = "b1"
size = "small"
[[obstacle]]
at = [3, 5]
region = "b2"
size = "large"
[[obstacle]]
at = [2, 3]
region = "r1"
visibility = "high"
'''


def load_error(path: Path) -> str:
    """Load ``path``, expect a ConfigError and return its message (checked to be one line naming the file)."""
    with pytest.raises(ConfigError) as info:
        load_campus(path)
    message = str(info.value)
    assert "\n" not in message, f"error message spans lines: {message!r}"
    assert message.startswith(f"{path}: "), message
    return message


# --- the positive case ---------------------------------------------------------------------------


def test_road_campus_loads_as_written(tmp_path: Path) -> None:
    campus = load_campus(write_campus(tmp_path, ROAD_CAMPUS))
    assert campus.name == "road"
    assert campus.description == "two offices on either side of a road"
    assert (campus.height, campus.width) == (5, 7)
    assert dict(campus.offices) == {"a": (0, 1), "b": (4, 5)}
    assert {at: o.kind for at, o in campus.obstacles.items()} == {
        (1, 1): "door",
        (3, 5): "door",
        (2, 3): "crosswalk",
    }
    assert dict(campus.obstacles[(3, 5)].features) == {"region": "b2", "size": "large"}
    assert dict(campus.obstacles[(2, 3)].features) == {"region": "r1", "visibility": "high"}
    assert campus.kind_features("door") == ("region", "size", "state", "time_of_day")
    assert campus.active_features("crosswalk") == ("region", "traffic")
    assert campus.feature_values("door", "time_of_day") == ("morning", "afternoon")
    np.testing.assert_allclose(campus.traffic_matrix, DEFAULT_TRAFFIC_MATRIX)
    np.testing.assert_allclose(campus.traffic_entry, [1 / 3] * 3)
    assert campus.door_hold_steps == 3


def test_road_campus_domain_states_and_shortest_path(tmp_path: Path) -> None:
    campus = load_campus(write_campus(tmp_path, ROAD_CAMPUS))
    domain = build_domain(campus)
    # 6 free cells + 2 offices + 8 per door + 12 per crosswalk.
    assert domain.n_states == 6 + 2 + 2 * 8 + 12
    # Closed doors (4 headings each) and crosswalk states (4 headings x 3 traffic values).
    assert len(domain.obstacle_states) == 2 * 4 + 12
    for start, goal in (("a", "b"), ("b", "a")):
        ssp = SSP(
            transitions=domain.transitions,
            costs=domain.costs,
            goals=domain.goal_states(*campus.offices[goal]),
            start=domain.cell_state(*campus.offices[start]),
        )
        ssp.validate()
        # move, open, move, move, move (onto C), cross, move, move (onto D), open, move.
        assert solve(ssp).values[ssp.start] == pytest.approx(10.0)


def test_builtin_names_load() -> None:
    for name in BUILTIN_CAMPUSES:
        campus = load_campus(name)
        assert campus.source == f"{name}.toml"
        assert campus.name == name


def _plain(campus: Campus) -> dict[str, object]:
    """Every field of ``campus`` as plain, comparable data (nested mappings as dicts, arrays as lists)."""
    return {
        "name": campus.name,
        "source": campus.source,
        "grid": campus.grid,
        "features": {kind: dict(table) for kind, table in campus.features.items()},
        "active": dict(campus.active),
        "obstacles": {at: (o.kind, o.at, dict(o.features)) for at, o in campus.obstacles.items()},
        "offices": dict(campus.offices),
        "traffic_matrix": campus.traffic_matrix.tolist(),
        "traffic_entry": campus.traffic_entry.tolist(),
        "door_hold_steps": campus.door_hold_steps,
        "description": campus.description,
        "attribution": campus.attribution,
        "extra": dict(campus.extra),
    }


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copied_campus_equals_the_original_and_stays_read_only(tmp_path: Path, how: str) -> None:
    road = load_campus(
        write_campus(tmp_path, ROAD_CAMPUS.replace("[[obstacle]]", "[dynamics]\ndoor_hold_steps = 5\n[[obstacle]]", 1))
    )
    for original in (road, load_campus("reference")):
        twin = pickle.loads(pickle.dumps(original)) if how == "pickle" else copy.deepcopy(original)
        assert twin is not original
        assert _plain(twin) == _plain(original)
        # Exactly as immutable as the original: read-only mappings all the way down, read-only arrays.
        assert isinstance(twin.features, MappingProxyType)
        assert all(isinstance(table, MappingProxyType) for table in twin.features.values())
        for mapping in (twin.active, twin.obstacles, twin.offices, next(iter(twin.obstacles.values())).features):
            assert isinstance(mapping, MappingProxyType)
            with pytest.raises(TypeError):
                mapping["new"] = "value"
        with pytest.raises(dataclasses.FrozenInstanceError):
            twin.name = "renamed"
        assert twin.traffic_matrix.flags.writeable == original.traffic_matrix.flags.writeable
        assert not twin.traffic_entry.flags.writeable
        assert not original.traffic_entry.flags.writeable
        # It behaves like the original: the same robot model, state for state and transition for transition.
        first, second = build_domain(original), build_domain(twin)
        assert first.states == second.states
        assert (first.transitions != second.transitions).nnz == 0
        assert (first.human_transitions != second.human_transitions).nnz == 0
        assert twin.kind_features("door") == original.kind_features("door")
        assert twin.global_features == original.global_features
        assert twin.door_hold_steps == (5 if original is road else original.door_hold_steps)


# --- loader errors: each names the file, the key or grid line, and the reason ---------------------

Edit = Callable[[str], str]


def swap(old: str, new: str) -> Edit:
    """ROAD_CAMPUS (or an edit of it) with the single occurrence of ``old`` replaced by ``new``."""

    def edit(text: str) -> str:
        assert text.count(old) == 1, f"test set-up: {old!r} must occur exactly once"
        return text.replace(old, new)

    return edit


def both(first: Edit, second: Edit) -> Edit:
    return lambda text: second(first(text))


def exactly(message: str) -> str:
    return re.escape(message)


def starting(prefix: str) -> str:
    return re.escape(prefix) + ".*"


#: id -> (how ROAD_CAMPUS is broken, a pattern for the message after "<file>: ").
LOADER_ERRORS: dict[str, tuple[Edit, str]] = {
    "unknown_grid_token": (swap(". . . C . . .", ". . . C . Z ."), r"grid line 3: unknown token 'Z' .*"),
    "ragged_grid": (
        swap("X D X X X X X", "X D X X X X"),
        starting("grid line 2: ragged grid: 6 cells, expected 7"),
    ),
    "empty_grid": (
        lambda t: t[: t.index('grid = """')] + 'grid = """\n\n' + t[t.index('"""\n[features.door]') :],
        exactly("grid: the grid is empty"),
    ),
    "obstacle_on_a_plain_cell": (
        swap("at = [2, 3]", "at = [2, 4]"),
        exactly("obstacle at [2, 4]: cell is '.', not a C or D cell"),
    ),
    "obstacle_outside_the_grid": (swap("at = [2, 3]", "at = [9, 3]"), exactly("obstacle at [9, 3]: outside the grid")),
    "obstacle_given_twice": (
        lambda t: t + '[[obstacle]]\nat = [1, 1]\nregion = "b2"\nsize = "large"\n',
        exactly("obstacle at [1, 1]: given twice"),
    ),
    "unknown_obstacle_feature": (
        swap('size = "large"', 'size = "large"\nweight = "heavy"'),
        exactly("obstacle at [3, 5].weight: unknown door feature 'weight'"),
    ),
    "crosswalk_feature_on_a_door": (
        swap('size = "small"', 'size = "small"\nvisibility = "low"'),
        exactly("obstacle at [1, 1].visibility: unknown door feature 'visibility'"),
    ),
    "unknown_obstacle_value": (
        swap('size = "large"', 'size = "huge"'),
        starting("obstacle at [3, 5].size: unknown value 'huge' (allowed: "),
    ),
    "missing_obstacle_value": (
        swap('visibility = "high"\n', ""),
        exactly("obstacle at [2, 3]: missing value for 'visibility'"),
    ),
    "unknown_active_feature": (
        swap('door = ["region", "state"]', 'door = ["region", "state", "colour"]'),
        exactly("active.door: unknown feature 'colour'"),
    ),
    "fewer_than_two_offices": (
        swap("X X X X X b X", "X X X X X . X"),
        starting("grid: needs at least two offices"),
    ),
    "no_office_at_all": (
        both(swap("X a X X X X X", "X . X X X X X"), swap("X X X X X b X", "X X X X X . X")),
        starting("grid: needs at least two offices"),
    ),
    "office_letter_twice": (swap("X X X X X b X", "X X X X X a X"), exactly("grid line 5: office 'a' appears twice")),
    "door_cell_without_obstacle_entry": (
        swap(". . . C . . .", ". . . C . . D"),
        exactly("grid line 3: D cell at [2, 6] has no [[obstacle]] entry"),
    ),
    "crosswalk_cell_without_obstacle_entry": (
        swap("X X X X X D X\n", "X X X X X D C\n"),
        exactly("grid line 4: C cell at [3, 6] has no [[obstacle]] entry"),
    ),
    "missing_door_state_feature": (
        both(swap('state = ["closed", "open"]\n', ""), swap('door = ["region", "state"]', 'door = ["region"]')),
        exactly("features.door: the dynamic feature 'state' must be declared"),
    ),
    "door_state_not_active": (
        swap('door = ["region", "state"]', 'door = ["region"]'),
        exactly("active.door: the dynamic feature 'state' must be active"),
    ),
    "missing_crosswalk_traffic_feature": (
        both(
            swap('traffic = ["empty", "light", "busy"]\n', ""),
            swap('crosswalk = ["region", "traffic"]', 'crosswalk = ["region"]'),
        ),
        exactly("features.crosswalk: the dynamic feature 'traffic' must be declared"),
    ),
    "door_state_values_are_fixed": (
        swap('state = ["closed", "open"]', 'state = ["shut", "open"]'),
        exactly('features.door.state: must be exactly ["closed", "open"]'),
    ),
    "repeated_feature_values": (
        swap('size = ["small", "large"]', 'size = ["small", "small"]'),
        exactly("features.door.size: values repeat"),
    ),
    "global_feature_clashing_with_a_kind_feature": (
        swap('time_of_day = ["morning", "afternoon"]', 'size = ["small", "large"]'),
        exactly("features.global.size: also declared for doors"),
    ),
    "toml_syntax_error": (swap('name = "road"', 'name = "road'), r".*line 2.*"),
    "unknown_top_level_key": (
        lambda t: "colour_scheme = 1\n" + t,
        starting("top level: unknown key 'colour_scheme' (allowed: "),
    ),
    "unknown_feature_kind": (
        swap("[features.global]", "[features.window]"),
        starting("features: unknown key 'window'"),
    ),
    "bad_traffic_matrix": (
        lambda t: t.replace("[[obstacle]]", "[dynamics]\ntraffic_matrix = [[1, 0]]\n[[obstacle]]", 1),
        exactly("dynamics.traffic_matrix: expected shape (3, 3), got (1, 2)"),
    ),
}


@pytest.mark.parametrize("case", list(LOADER_ERRORS))
def test_a_broken_campus_file_is_one_line_naming_the_place(tmp_path: Path, case: str) -> None:
    edit, expected = LOADER_ERRORS[case]
    path = write_campus(tmp_path, edit(ROAD_CAMPUS))
    message = load_error(path)  # one line, starting with the file
    assert re.fullmatch(expected, message[len(f"{path}: ") :]), message


def test_non_existent_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.toml"
    message = load_error(path)
    assert message.startswith(f"{path}: no such campus file (built-in campuses: small, large, reference)")


def test_unknown_builtin_name_is_treated_as_a_missing_file() -> None:
    with pytest.raises(ConfigError, match=r"^medium: no such campus file"):
        load_campus("medium")


def test_grid_errors_name_the_line_of_the_grid_text_even_after_blank_lines(tmp_path):
    path = write_campus(
        tmp_path,
        'grid = """\na . b\n\n. . D\n"""\n'
        '[features.door]\nstate = ["closed", "open"]\n'
        '[features.crosswalk]\ntraffic = ["empty", "light", "busy"]\n'
        '[active]\ndoor = ["state"]\ncrosswalk = ["traffic"]\n',
        "blank.toml",
    )
    with pytest.raises(ConfigError, match=r"grid line 3: D cell at \[1, 2\] has no \[\[obstacle\]\] entry"):
        load_campus(path)
