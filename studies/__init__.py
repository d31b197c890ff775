"""Studies: one experiment per module, run as ``multicas study NAME`` (outputs under ``runs/``)."""

from __future__ import annotations

import pkgutil
from pathlib import Path


def available() -> list[str]:
    """The names of the studies in this package, as the CLI spells them (``reproduce-seed``)."""
    return sorted(
        m.name.replace("_", "-")
        for m in pkgutil.iter_modules([str(Path(__file__).parent)])
        if not m.name.startswith("_") and m.name != "common"
    )
