"""Fixtures of the multicas tests: a one-row campus with one obstacle between two offices; a Zenoh peer pair and
fresh run ids for the service tests."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from campus_files import campus_from_text

from multicas.campus import Campus
from multicas.transport import peer_pair

#: A one-row campus "a <token> b": office, one obstacle, office.
LINE_CAMPUS = """
name = "line"
grid = "a {token} b"
[features.door]
region = ["b1"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
traffic = ["empty", "light", "busy"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
[[obstacle]]
at = [0, 1]
region = "{region}"
"""


@pytest.fixture
def line_campus(tmp_path: Path) -> Callable[[str], Campus]:
    """``line_campus(token)``: the campus "a <token> b" with a door ("D") or a crosswalk ("C") in the middle."""

    def make(token: str) -> Campus:
        text = LINE_CAMPUS.format(token=token, region="b1" if token == "D" else "r1")
        return campus_from_text(tmp_path, text, f"line_{token}.toml")

    return make


_runs = itertools.count()


@pytest.fixture(scope="module")
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two connected Zenoh peers on loopback, one pair per test module."""
    with peer_pair() as sessions:
        yield sessions


@pytest.fixture
def run() -> str:
    """A run id no other test of the session uses."""
    return f"disc{next(_runs)}"
