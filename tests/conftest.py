"""Shared fixtures: a tiny hand-made campus (written to a temporary file) and the built-in reference campus."""

from __future__ import annotations

from pathlib import Path

import pytest

from multicas.campus import Campus, load_campus

#: Four offices, two doors, two crosswalks, one global feature, a non-uniform traffic entry (so that
#: tau differs from T on entering a crosswalk). 48 domain states with the initial active features.
TINY_CAMPUS = """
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
[dynamics]
traffic_entry = [0.5, 0.3, 0.2]
[[obstacle]]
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


@pytest.fixture
def credentials(tmp_path: Path) -> Path:
    """A fresh credentials file (every role and robot_0 .. robot_3), mode 0600, as `multicas credentials` writes."""
    from multicas.transport.security import generate_credentials, identities

    return generate_credentials(tmp_path / "credentials", identities(4)).path


def write_campus(directory: Path, text: str, name: str = "campus.toml") -> Path:
    """Write a campus TOML text to ``directory / name`` and return the path."""
    path = directory / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def tiny_campus(tmp_path_factory: pytest.TempPathFactory) -> Campus:
    """The tiny campus above, loaded from a file like a user's campus (immutable, so shared)."""
    return load_campus(write_campus(tmp_path_factory.mktemp("tiny"), TINY_CAMPUS))


@pytest.fixture(scope="session")
def reference_campus() -> Campus:
    """The built-in pyCAS reference campus (836 domain states)."""
    return load_campus("reference")
