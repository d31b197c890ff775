"""multicas: competence-aware systems for many robots and many human operators.

The core (this package) plans with levels of autonomy, learns feedback profiles from human feedback
and discovers missing state features (Basich et al., "Improving Competence for Reliable Autonomy").
It never imports :mod:`envs` or :mod:`operators` outside :mod:`multicas.runtime` and
:mod:`multicas.cli`, so the learning code cannot read the operators' true rules.
"""

from __future__ import annotations

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["__version__"]
