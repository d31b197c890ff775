"""The runtime: wires the PettingZoo campus, the CAS agents, the operators and discovery into a run.

=================  ==========================================================================
module             what
=================  ==========================================================================
``config``         :class:`RunConfig`, every choice of a run, validated
``loop``           :func:`run`: the episode loop
``robots``         the robots as the loop drives them: agents in this process (typed starts and totals)
``remote``         the world's side of agent processes: one message per step, deadlines, liveliness
``world``          ``multicas world``: the loop with its robots in agent processes
``agent_process``  ``multicas agent``: one or several robots' agents as a process
``world_messages`` the world/agent messages and their total decoders
``observations``   a robot's reset and step observations in those messages, and their decoders
``launch``         ``multicas launch``: a topology of processes over one router
``evaluation``     truth-side metrics (level-optimality against the operators' competence)
``wiring``         the operator pool as an authority, the discovery engines, the transport
``transports``     the memory and Zenoh transports, picked from one table
``outputs``        the metrics and discovery rows and the run folder
``progress``       the progress bar
=================  ==========================================================================

This package (with :mod:`multicas.cli`) is the only part of :mod:`multicas` that may import :mod:`envs`
and :mod:`operators`; the truth it takes from :mod:`operators.truth` goes to the metrics only.
"""

from __future__ import annotations

from multicas.runtime.config import DISCOVERY_ALIASES, DISCOVERY_MODES, LEARNERS, TRANSPORTS, RunConfig
from multicas.runtime.loop import run
from multicas.runtime.outputs import DISCOVERY_COLUMNS, METRIC_COLUMNS, RunResult

__all__ = [
    "DISCOVERY_ALIASES",
    "DISCOVERY_COLUMNS",
    "DISCOVERY_MODES",
    "LEARNERS",
    "METRIC_COLUMNS",
    "TRANSPORTS",
    "RunConfig",
    "RunResult",
    "run",
]
