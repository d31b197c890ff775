"""Campus files written in the tests: the tiny hand-made campus and the one helper that writes campus text to a file.

Every test that needs a campus of its own writes it with :func:`write_campus` (or loads it at once with
:func:`campus_from_text`); the tiny campus is :data:`TINY_CAMPUS` (the ``tiny_campus`` fixture of
``tests/conftest.py``), or :func:`tiny_campus_toml` for the variations a test needs.
"""

from __future__ import annotations

from pathlib import Path

from multicas.campus import Campus, load_campus

#: The part of the tiny campus between its ``[active]`` table and its obstacles.
TINY_DYNAMICS = """[dynamics]
traffic_entry = [0.5, 0.3, 0.2]
"""


def tiny_campus_toml(*, dynamics: bool = True) -> str:
    """The tiny campus: four offices, two doors, two crosswalks, one global feature.

    With ``dynamics`` (the default) the traffic entry is non-uniform, so that tau differs from T on entering a
    crosswalk; without it the file has no ``[dynamics]`` table (for tests that append one of their own).
    """
    return f"""
name = "tiny"
grid = '''
a . D . b
C X X X C
c . D . d
'''
[features.door]
region = ["b1", "b2"]
size = ["small", "large"]
mechanism = ["push", "pull"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
visibility = ["low", "high"]
traffic = ["empty", "light", "busy"]
[features.global]
time_of_day = ["morning", "evening"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
{TINY_DYNAMICS if dynamics else ""}[[obstacle]]
at = [0, 2]
region = "b1"
size = "small"
mechanism = "push"
[[obstacle]]
at = [2, 2]
region = "b2"
size = "large"
mechanism = "pull"
[[obstacle]]
at = [1, 0]
region = "r1"
visibility = "low"
[[obstacle]]
at = [1, 4]
region = "r1"
visibility = "high"
"""


#: Four offices, two doors, two crosswalks, one global feature, a non-uniform traffic entry (so that
#: tau differs from T on entering a crosswalk). 48 domain states with the initial active features.
TINY_CAMPUS = tiny_campus_toml()


def write_campus(directory: Path, text: str = TINY_CAMPUS, name: str = "campus.toml") -> Path:
    """Write a campus TOML text to ``directory / name`` and return the path."""
    path = directory / name
    path.write_text(text, encoding="utf-8")
    return path


def campus_from_text(directory: Path, text: str = TINY_CAMPUS, name: str = "campus.toml") -> Campus:
    """Write a campus TOML text to ``directory / name`` and load it like a user's campus file."""
    return load_campus(write_campus(directory, text, name))
