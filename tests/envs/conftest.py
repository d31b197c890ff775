"""Fixtures for the env tests: a tiny campus with 8 offices, corridors for hand-checked scenarios.

(The root conftest's ``tiny_campus`` has 4 offices; the 8-robot tests need 8, hence ``tiny8``.)
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from campus_files import write_campus

from multicas.campus import Campus, load_campus, parse_campus

#: 6 x 7, 8 offices (a-h), 3 doors, 2 crosswalks (one crossed west-east, one north-south).
TINY8_TOML = '''
name = "tiny8"
grid = """
a . D . b . c
. X X . X X .
d . C . . D e
X X X C X X X
f . D . . . g
. X . . X . h
"""
[features.door]
region = ["b1", "b2"]
size = ["small", "large"]
mechanism = ["pull", "push"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1", "r2"]
visibility = ["low", "high"]
traffic = ["empty", "light", "busy"]
[features.global]
time_of_day = ["morning", "afternoon"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
global = []
[[obstacle]]
at = [0, 2]
region = "b1"
size = "small"
mechanism = "push"
[[obstacle]]
at = [2, 5]
region = "b2"
size = "large"
mechanism = "pull"
[[obstacle]]
at = [4, 2]
region = "b2"
size = "small"
mechanism = "pull"
[[obstacle]]
at = [2, 2]
region = "r1"
visibility = "low"
[[obstacle]]
at = [3, 3]
region = "r2"
visibility = "high"
'''

#: Feature tables shared by the corridor campuses below.
_CORRIDOR_FEATURES = """
[features.door]
region = ["b1"]
size = ["small", "large"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
traffic = ["empty", "light", "busy"]
[features.global]
time_of_day = ["morning", "afternoon"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
"""


def make_campus(text: str, source: str = "test.toml") -> Campus:
    """Parse a campus TOML string."""
    return parse_campus(tomllib.loads(text), source)


def corridor(grid: str, obstacles: str, dynamics: str = "", name: str = "corridor") -> Campus:
    """A campus with the corridor feature tables, the given grid, obstacle tables and dynamics."""
    return make_campus(f'name = "{name}"\ngrid = """\n{grid}\n"""\n{_CORRIDOR_FEATURES}\n{obstacles}\n{dynamics}')


#: Traffic that cycles empty -> light -> busy -> empty every step, starting empty.
CYCLING_TRAFFIC = """
[dynamics]
traffic_matrix = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]
traffic_entry = [1.0, 0.0, 0.0]
"""


@pytest.fixture(scope="session")
def tiny8_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny campus with 8 offices as a TOML file."""
    return write_campus(tmp_path_factory.mktemp("campus"), TINY8_TOML, "tiny8.toml")


@pytest.fixture(scope="session")
def tiny8_campus(tiny8_path: Path) -> Campus:
    """The tiny campus with 8 offices."""
    return load_campus(tiny8_path)


@pytest.fixture
def door_line() -> Campus:
    """``a . D . b`` in one row: a door between two offices."""
    return corridor("a . D . b", '[[obstacle]]\nat = [0, 2]\nregion = "b1"\nsize = "small"')


@pytest.fixture
def crosswalk_line() -> Campus:
    """``a . C . b`` in one row with the cycling traffic."""
    return corridor("a . C . b", '[[obstacle]]\nat = [0, 2]\nregion = "r1"', CYCLING_TRAFFIC)


@pytest.fixture
def make_corridor():
    """The :func:`corridor` factory, for tests that build their own small campus."""
    return corridor
