"""Runs keep what they finished, and a resumed run gives exactly the outputs of an uninterrupted one.

Interruptions: a stop request in the middle of an episode (what SIGINT does), SIGINT and SIGTERM to the
``multicas run`` process, and SIGKILL (no chance to clean up: the resume point may be older than the
last finished episode, whose rows and records are then redone).
"""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from service_helpers import episodes_written

from multicas.errors import ConfigError, RunInterrupted
from multicas.runtime import RunConfig, run
from multicas.runtime.folder import RESUME_FILE
from multicas.runtime.resume import ResumePoint, ResumeWriter, load_point
from multicas.runtime.signals import StopRequest
from multicas.transport.config import wait_until

FILES = ("metrics.csv", "discoveries.csv", "baselines.csv")


class StopAfter(StopRequest):
    """A stop request that arrives after ``checks`` checks (the loop checks before every env step)."""

    def __init__(self, checks: int) -> None:
        super().__init__()
        self.left = checks

    def check(self) -> None:
        self.left -= 1
        if self.left == 0:
            self.set(signal.SIGINT)
        super().check()


def config(out: Path, transport: str = "memory", **kw: object) -> RunConfig:
    base: dict[str, Any] = {
        "campus": "small",
        "pool": "default",
        "robots": 2,
        "episodes": 8,
        "seed": 4,
        "profile": "counts",
        "transport": transport,
        "out": str(out),
        "checkpoint_every": 3,
    }
    return RunConfig(**{**base, **kw})


def records(path: Path) -> list[tuple[object, ...]]:
    with sqlite3.connect(path) as conn:
        return conn.execute("SELECT * FROM feedback ORDER BY record_id").fetchall()


def assert_same_run(a: Path, b: Path) -> None:
    for name in FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert records(a / "feedback.sqlite") == records(b / "feedback.sqlite")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("whole") / "run"
    run(config(out), progress=False)
    return out


@pytest.mark.parametrize("checks", [1, 100, 230])  # of 281 checks in all
def test_a_stopped_run_keeps_its_episodes_and_resumes_to_the_same_outputs(
    checks: int, uninterrupted: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    with pytest.raises(RunInterrupted) as info:
        run(config(out), progress=False, stop=StopAfter(checks))
    assert info.value.signum == signal.SIGINT
    state = json.loads((out / "config.json").read_text(encoding="utf-8"))
    done = state["episodes_done"]
    assert state["status"] == "RunInterrupted: interrupted by SIGINT"
    lines = (out / "metrics.csv").read_text(encoding="utf-8").splitlines()
    assert len(lines) == 1 + 2 * done  # the header and every finished episode, nothing of the one stopped
    assert (out / "summary.md").is_file()
    if done:
        assert (out / RESUME_FILE).is_file()
        episodes = {r[4] for r in records(out / "feedback.sqlite")}
        assert max(episodes) <= done  # the stopped episode's records may be there; resuming drops them
        resumed = run(config(out), progress=False, existing="resume")
        assert resumed.episodes_done == 8
        assert resumed.status == "complete"
        assert_same_run(out, uninterrupted)
        assert json.loads((out / "config.json").read_text(encoding="utf-8"))["status"] == "complete"
    else:
        with pytest.raises(ConfigError, match="no resume point"):
            run(config(out), progress=False, existing="resume")


@pytest.mark.zenoh
def test_over_zenoh_a_stopped_run_resumes_to_the_same_outputs(tmp_path: Path) -> None:
    whole, part = tmp_path / "whole", tmp_path / "part"
    run(config(whole, "zenoh", episodes=5), progress=False)
    with pytest.raises(RunInterrupted):
        run(config(part, "zenoh", episodes=5), progress=False, stop=StopAfter(120))  # of 182
    run(config(part, "zenoh", episodes=5), progress=False, existing="resume")
    assert_same_run(part, whole)


def test_a_resumed_run_may_grow_and_must_otherwise_be_the_same(uninterrupted: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    run(config(out, episodes=5, checkpoint_every=0), progress=False)
    with pytest.raises(ConfigError, match="--robots 3 differs"):
        run(config(out, episodes=8, robots=3, checkpoint_every=0), progress=False, existing="resume")
    with pytest.raises(ConfigError, match="finished 5"):
        run(config(out, episodes=4, checkpoint_every=0), progress=False, existing="resume")
    run(config(out, episodes=8, checkpoint_every=0), progress=False, existing="resume")
    whole = tmp_path / "whole"
    run(config(whole, checkpoint_every=0), progress=False)
    assert_same_run(out, whole)
    with pytest.raises(ConfigError, match="no run to resume"):
        run(config(tmp_path / "empty"), progress=False, existing="resume")


def _cli(out: Path, *extra: str) -> subprocess.Popen[str]:
    argv = ["run", "--campus", "small", "--robots", "2", "--episodes", "30", "--seed", "4", "--profile", "counts"]
    argv += ["--out", str(out), "--quiet", *extra]
    return subprocess.Popen(
        [sys.executable, "-m", "multicas.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


@pytest.mark.zenoh
@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143), (signal.SIGKILL, -9)])
def test_signals_to_the_cli_stop_it_and_resume_gives_the_uninterrupted_outputs(
    signum: int, code: int, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    proc = _cli(out)
    assert wait_until(lambda: episodes_written(out) >= 3 or proc.poll() is not None, 120.0)
    proc.send_signal(signum)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr
    if signum != signal.SIGKILL:
        lines = stderr.strip().splitlines()
        assert len(lines) == 1, stderr
        assert f"interrupted by {signal.Signals(signum).name}" in lines[0]
        assert "continue with --resume" in lines[0]
        assert "Traceback" not in stderr
    assert 3 <= episodes_written(out) < 30
    resumed = _cli(out, "--resume")
    _, stderr = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, stderr
    whole = tmp_path / "whole"
    uninterrupted = _cli(whole)
    uninterrupted.communicate(timeout=300)
    assert_same_run(out, whole)


def test_live_objects_are_stored_by_name_and_only_the_loader_puts_them_back(tmp_path: Path) -> None:
    """The campus a point refers to is the run's own object again; a name the loader lacks is refused."""
    campus, other = object(), object()
    path = tmp_path / RESUME_FILE
    ResumeWriter(path, {"campus": campus}, last_episode=0).write(ResumePoint(0, {"map": campus, "n": [1, 2.5, "x"]}))
    point = load_point(path, {"campus": other})
    assert point.state == {"map": other, "n": [1, 2.5, "x"]}
    assert point.state["map"] is other  # type: ignore[index]
    with pytest.raises(ConfigError, match="unknown live object 'campus'"):
        load_point(path, {})
