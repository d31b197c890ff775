"""``tools/lo_failures.py``: the diagnosis of where a robot misses chi adds up and names a cause for each miss."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import lo_failures  # noqa: E402

from multicas.agent import CASAgent  # noqa: E402
from multicas.campus import Campus, load_campus  # noqa: E402
from multicas.runtime import RunConfig  # noqa: E402
from operators.pool import OperatorPool, load_pool  # noqa: E402


def _agent_after(episodes: int, learner: str = "cas") -> tuple[CASAgent, Campus, OperatorPool]:
    config = RunConfig(
        campus="small",
        pool="paper",
        robots=1,
        episodes=episodes,
        seed=3,
        transport="memory",
        learner=learner,
        discovery="shared" if learner == "cas" else "off",
    )
    _, local = lo_failures.run_and_keep(config)
    campus = load_campus("small")
    return next(iter(local.agents.values())), campus, load_pool("paper", campus)


def test_every_miss_is_counted_once_with_a_cause() -> None:
    agent, campus, pool = _agent_after(12)
    lo_plan, lo_estimate, misses, scored = lo_failures.diagnose(agent, campus, pool)
    assert scored > 0
    assert 0.0 <= lo_plan <= 1.0
    assert 0.0 <= lo_estimate <= 1.0
    missed = sum(len(rows) for rows in misses.values())
    assert missed == round((1.0 - lo_plan) * scored)
    assert {m.cause for rows in misses.values() for m in rows} <= {"exploration", "kappa", "estimate", "unasked"}
    # A context is "unasked" exactly when it holds no answer at either level.
    for rows in misses.values():
        for m in rows:
            assert (m.cause == "unasked") == (m.cause in ("estimate", "unasked") and m.answers == (0, 0))
    # Exploration misses are exactly where the estimate's plan is right: the estimate scores at least their share.
    exploration = sum(m.cause == "exploration" for rows in misses.values() for m in rows)
    assert lo_estimate >= lo_plan + exploration / scored - 1e-9
    text = lo_failures.report(lo_plan, lo_estimate, misses, scored, top=5)
    assert text.splitlines()[0].startswith("obstacle level-optimality over every goal")


def test_a_robot_that_never_learns_misses_where_its_initial_kappa_forbids_chi() -> None:
    agent, campus, pool = _agent_after(1, learner="initial")
    lo_plan, _, misses, _ = lo_failures.diagnose(agent, campus, pool)
    assert lo_plan < 0.5
    causes = {m.cause for rows in misses.values() for m in rows}
    assert "kappa" in causes  # initial kappa {0, 1}: where chi is 2 or 3 it cannot be reached


def test_the_cli_rejects_a_robot_that_does_not_exist() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "lo_failures.py"), "--campus", "small", "--robot", "3"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 2
    assert "--robot" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
