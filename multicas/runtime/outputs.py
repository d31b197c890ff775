"""What a run produces: its metrics and discovery rows, and the output folder written from them."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from multicas import __version__
from multicas.campus import Campus
from multicas.discovery import DiscoveryResult
from multicas.report import format_tables, plot_run, robot_summary, write_csv
from multicas.runtime.config import RunConfig
from operators.pool import OperatorPool

#: The columns of ``metrics.csv``, one row per episode and robot.
METRIC_COLUMNS = (
    "episode",
    "robot",
    "level_optimality_all",
    "level_optimality_visited",
    "expected_cost",
    "incurred_cost",
    "signals",
    "signals_cumulative",
    "active_features",
    "operator_wait_steps",
    "level_optimality_obstacle_action",
    "steps",
    "reached_goal",
    "start",
    "goal",
)
#: The columns of ``discoveries.csv``, one row per accepted discriminator.
DISCOVERY_COLUMNS = ("episode", "robot", "obstacle", "features", "score", "gain", "accuracy_current", "accuracy_new")

MetricsRow = dict[str, object]


@dataclass(slots=True)
class RunResult:
    """What a run produced (also written to files when ``out`` is set)."""

    config: RunConfig
    metrics: list[MetricsRow] = field(default_factory=list)
    discoveries: list[MetricsRow] = field(default_factory=list)
    operators: dict[str, dict[str, int]] = field(default_factory=dict)
    wall_s: float = 0.0
    out: Path | None = None


def discovery_row(episode: int, scope: str, result: DiscoveryResult) -> MetricsRow:
    """The ``discoveries.csv`` row of an accepted discriminator (``scope``: "shared" or the robot)."""
    return {
        "episode": episode,
        "robot": scope,
        "obstacle": result.kind,
        "features": "+".join(result.features),
        "score": round(float(result.score), 6),
        "gain": round(float(result.gain), 6),
        "accuracy_current": round(float(result.accuracy_current), 6),
        "accuracy_new": round(float(result.accuracy_new), 6),
    }


def write_outputs(result: RunResult, campus: Campus, pool: OperatorPool, save_records: Callable[[Path], None]) -> Path:
    """Write config.json, metrics.csv, discoveries.csv, feedback.sqlite (``save_records``), summary.md, plots."""
    out = Path(result.config.out)
    out.mkdir(parents=True, exist_ok=True)
    config = {
        **asdict(result.config),
        "version": __version__,
        "campus_source": campus.source,
        "campus_name": campus.name,
        "operators": list(pool.ids),
        "assignment": pool.assignment,
        "wall_s": round(result.wall_s, 3),
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    write_csv(out / "metrics.csv", METRIC_COLUMNS, result.metrics)
    write_csv(out / "discoveries.csv", DISCOVERY_COLUMNS, result.discoveries)
    save_records(out / "feedback.sqlite")
    plot_run(out / "metrics.csv", out / "discoveries.csv", out)
    robots = robot_summary(result.metrics, result.discoveries)
    table = format_tables(robots, result.operators)
    run = result.config
    summary = [
        f"# multicas run: {campus.name}, {run.robots} robot(s), {run.episodes} episodes",
        "",
        f"seed {run.seed}, pool `{run.pool}` ({', '.join(pool.ids)}, {pool.assignment}), discovery "
        f"{run.discovery}, profile {run.profile}, transport {run.transport}, {result.wall_s:.1f} s",
        "",
        "```",
        table,
        "```",
        "",
        "LO = level-optimality of the plan each robot starts an episode with, over all obstacle states",
        "(closed doors and crosswalks) and over the ones it has visited; cost err = mean |incurred - expected| /",
        "expected over the last 10 episodes. Plots: level_optimality.png, signals.png.",
    ]
    (out / "summary.md").write_text("\n".join(summary) + "\n", encoding="utf-8")
    return out
