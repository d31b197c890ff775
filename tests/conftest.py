"""Shared fixtures: the tiny hand-made campus of ``campus_files`` (written to a temporary file) and the built-in
reference campus. Tests that write a campus of their own use ``campus_files.write_campus``."""

from __future__ import annotations

from pathlib import Path

import pytest
from campus_files import TINY_CAMPUS, write_campus

from multicas.campus import Campus, load_campus


@pytest.fixture(scope="session")
def tiny_campus(tmp_path_factory: pytest.TempPathFactory) -> Campus:
    """The tiny campus (``campus_files.TINY_CAMPUS``) loaded from a file like a user's (immutable, so shared)."""
    return load_campus(write_campus(tmp_path_factory.mktemp("tiny"), TINY_CAMPUS))


@pytest.fixture(scope="session")
def reference_campus() -> Campus:
    """The built-in pyCAS reference campus (836 domain states)."""
    return load_campus("reference")


@pytest.fixture
def credentials(tmp_path: Path) -> Path:
    """A fresh credentials file (every role and robot_0 .. robot_3), mode 0600, as `multicas credentials` writes."""
    from multicas.transport.security import generate_credentials, identities

    return generate_credentials(tmp_path / "credentials", identities(4)).path
