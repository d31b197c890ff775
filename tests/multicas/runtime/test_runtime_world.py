"""``multicas world`` and ``multicas agent`` as real processes over one authenticated router.

The same seed gives the same metrics as the in-process run (with a generous deadline no step is missed,
which ``config.json`` says); an agent process that is killed is named and the run finishes without it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from multicas.cli import main
from multicas.runtime import RunConfig, run
from multicas.runtime.launch import Launch, load_topology
from multicas.transport.config import wait_until

pytestmark = pytest.mark.zenoh

TOPOLOGY = """
[run]
campus = "small"
robots = 2
episodes = {episodes}
profile = "{profile}"
seed = 3
max_cycles = 60
checkpoint_every = {checkpoint}
out = "{out}"
run_id = "worlds"

[agents]
processes = {processes}
step_deadline = {deadline}
"""
#: The columns a robot's learning decides (everything but wall-clock effects).
LEARNING = ("policy_regret", "level_optimality_obstacle", "expected_cost", "signals", "active_features", "steps")


def topology(
    tmp_path: Path,
    *,
    episodes: int,
    processes: int,
    profile: str = "counts",
    deadline: float = 30.0,
    checkpoint: int = 0,
):
    path = tmp_path / "topology.toml"
    text = TOPOLOGY.format(
        episodes=episodes,
        processes=processes,
        profile=profile,
        deadline=deadline,
        out=tmp_path / "run",
        checkpoint=checkpoint,
    )
    path.write_text(text, encoding="utf-8")
    return load_topology(path)


def test_two_robots_in_one_agent_process_learn_exactly_as_in_process(tmp_path: Path) -> None:
    """Checkpoints included: the world scores the task regret from the plans towards every office."""
    job = Launch(topology(tmp_path, episodes=4, processes=1, profile="ga2m", checkpoint=2))
    try:
        job.start()
        assert job.supervise() == 0
    finally:
        job.stop()
    local = tmp_path / "memory"
    config = RunConfig(campus="small", robots=2, episodes=4, profile="ga2m", seed=3, max_cycles=60, checkpoint_every=2)
    run(dataclasses.replace(config, transport="memory", out=str(local)), progress=False)
    world = json.loads((tmp_path / "run" / "config.json").read_text())["world"]
    assert world["missed_actions"] == 0  # no step missed its deadline, so the runs must agree exactly
    assert world["agent_processes"] == {"robot_0": ["robot_0", "robot_1"]}
    assert world["agents_lost"] == []
    for name in ("metrics.csv", "discoveries.csv", "baselines.csv"):
        assert (tmp_path / "run" / name).read_text() == (local / name).read_text(), name
    header = (local / "metrics.csv").read_text().splitlines()[0].split(",")
    assert set(LEARNING) <= set(header)
    column = header.index("policy_regret_tasks")
    scored = [row.split(",")[column] for row in (local / "metrics.csv").read_text().splitlines()[1:]]
    assert sum(value not in ("", "nan") for value in scored) == 2 * 3  # episodes 0, 2 and 3 (the last), 2 robots


def test_feature_updates_reach_the_agent_processes_as_they_reach_agents_in_process(tmp_path: Path) -> None:
    """Eight robots of the paper's pool find a feature within a few episodes (shared discovery as a process)."""
    path = tmp_path / "topology.toml"
    settings = (
        'campus = "small"\npool = "paper"\nrobots = 8\nepisodes = 4\nprofile = "counts"\nseed = 1\nmax_cycles = 60'
    )
    text = f'[run]\n{settings}\nout = "{tmp_path / "run"}"\nrun_id = "found"\n[agents]\nprocesses = 2\n'
    path.write_text(text, encoding="utf-8")
    job = Launch(load_topology(path))
    try:
        job.start()
        assert job.supervise() == 0
    finally:
        job.stop()
    config = RunConfig(campus="small", pool="paper", robots=8, episodes=4, profile="counts", seed=1, max_cycles=60)
    run(dataclasses.replace(config, transport="memory", out=str(tmp_path / "memory")), progress=False)
    found = (tmp_path / "memory" / "discoveries.csv").read_text().splitlines()
    assert len(found) > 1  # a feature was accepted, and every robot adopted it for the next episode
    for name in ("metrics.csv", "discoveries.csv", "baselines.csv"):
        assert (tmp_path / "run" / name).read_text() == (tmp_path / "memory" / name).read_text(), name


def test_a_killed_agent_process_is_named_and_the_run_finishes_without_it(tmp_path: Path, capsys) -> None:
    episodes = 8
    job = Launch(topology(tmp_path, episodes=episodes, processes=2, deadline=0.5))
    metrics = tmp_path / "run" / "metrics.csv"
    try:
        job.start()
        assert wait_until(lambda: metrics.is_file() and len(metrics.read_text().splitlines()) > 2, 120.0)
        job.pieces["agent-robot_1"].kill()
        assert job.supervise() == 1  # a piece is missing: the launch says so
    finally:
        job.stop()
    assert "agent-robot_1 exited with code -9" in capsys.readouterr().err
    assert job.run is not None
    assert job.run.returncode == 0  # the world finished the run
    rows = metrics.read_text().splitlines()[1:]
    assert len(rows) == 2 * episodes
    world = json.loads((tmp_path / "run" / "config.json").read_text())["world"]
    assert world["agents_lost"] == ["robot_1"]
    assert world["missed_by_robot"]["robot_1"] > 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["status"] == "complete"
    assert "processes that left: robot_1" in (tmp_path / "run" / "summary.md").read_text()


@pytest.mark.parametrize(
    ("argv", "reason"),
    [
        (["world", "--agents-at", "tcp/127.0.0.1:1", "--insecure", "--out", "x"], "needs --run-id"),
        (["world", "--agents-at", "tcp/10.1.1.1:7447", "--run-id", "r", "--insecure"], "outside 127.0.0.0/8"),
        (["world", "--agents-at", "tcp/127.0.0.1:1", "--run-id", "r", "--step-deadline", "0"], "--step-deadline"),
        (["agent", "--run", "r", "--robot", "bob", "--connect", "tcp/127.0.0.1:1", "--insecure"], "not a robot id"),
        (["agent", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--insecure"], "--robot ID or --robots"),
        (["agent", "--run", "r", "--robots", "robot_0,robot_0", "--connect", "tcp/127.0.0.1:1"], "twice"),
    ],
)
def test_bad_world_and_agent_flags_exit_2_with_one_line(tmp_path: Path, capsys, argv, reason: str) -> None:
    if argv[0] == "world":
        argv = [*argv, "--out", str(tmp_path / "out")] if "--out" not in argv else argv
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert reason in err[0]
