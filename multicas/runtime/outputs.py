"""What a run produces: its metrics and discovery rows, and the files written from them when it ends."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from multicas import __version__
from multicas.campus import Campus
from multicas.consistency import CONSISTENCY_COLUMNS, format_consistency
from multicas.discovery import DiscoveryResult
from multicas.discovery.engine import result_summary
from multicas.feedback import FeedbackRecord
from multicas.report import baseline_summary, format_tables, plot_run, robot_summary, write_csv
from multicas.runtime.config import RunConfig
from multicas.runtime.folder import write_config
from operators.pool import OperatorPool

#: The columns of ``metrics.csv``, one row per episode and robot. The first ones are the honest measures of
#: competence (:mod:`multicas.runtime.evaluation`): ``policy_regret`` (what the plan the robot starts the
#: episode with costs under the truth, relative to the optimum), ``level_optimality_obstacle`` (the level it
#: would use for the obstacle action at every door and crosswalk state that can occur, against chi) and
#: ``policy_regret_tasks`` (the mean regret over every start and goal, at checkpoints only); the paper's
#: level-optimality (all obstacle states, visited ones) follows for comparison. The last two count faults:
#: ``timeouts`` (the robot's feedback requests that got no answer in time or failed; they count as no
#: approval) and ``outage_steps`` (its steps while an operator of the pool was gone).
METRIC_COLUMNS = (
    "episode",
    "robot",
    "policy_regret",
    "level_optimality_obstacle",
    "policy_regret_tasks",
    "level_optimality_all",
    "level_optimality_visited",
    "expected_cost",
    "incurred_cost",
    "signals",
    "signals_cumulative",
    "active_features",
    "operator_wait_steps",
    "steps",
    "reached_goal",
    "start",
    "goal",
    "timeouts",
    "outage_steps",
)
#: The columns of ``baselines.csv``: the never-learning baselines scored on every robot's task.
BASELINE_COLUMNS = (
    "episode",
    "robot",
    "baseline",
    "policy_regret",
    "level_optimality_obstacle",
    "level_optimality_all",
)
#: The columns of ``discoveries.csv``, one row per accepted discriminator.
DISCOVERY_COLUMNS = (
    "episode",
    "robot",
    "obstacle",
    "features",
    "score",
    "gain",
    "accuracy_current",
    "accuracy_new",
    "p_value",
    "validation_rows",
    "explains",
    "removed",
)

MetricsRow = dict[str, object]


@dataclass(slots=True)
class RunResult:
    """What a run produced (also written to files when ``out`` is set)."""

    config: RunConfig
    metrics: list[MetricsRow] = field(default_factory=list)
    discoveries: list[MetricsRow] = field(default_factory=list)
    baselines: list[MetricsRow] = field(default_factory=list)
    operators: dict[str, dict[str, int]] = field(default_factory=dict)
    #: ``operators.csv``: each operator's consistency estimated from the records, and the pool's alpha.
    consistency: list[MetricsRow] = field(default_factory=list)
    pool_alpha: float = float("nan")
    #: Every feedback record of the run, in publication order.
    records: list[FeedbackRecord] = field(default_factory=list)
    wall_s: float = 0.0
    out: Path | None = None
    #: "complete", or why the run stopped early (its outputs hold every episode it finished).
    status: str = "complete"
    episodes_done: int = 0
    #: With agent processes: missed actions (the robot waited) per robot, and the agent processes that left.
    world: dict[str, object] = field(default_factory=dict)


def discovery_row(episode: int, scope: str, result: DiscoveryResult) -> MetricsRow:
    """The ``discoveries.csv`` row of an accepted discriminator (``scope``: "shared" or the robot)."""
    return {"episode": episode, "robot": scope, **result_summary(result)}


def config_body(result: RunResult, campus: Campus, pool: OperatorPool) -> dict[str, object]:
    """What ``config.json`` holds: the RunConfig, where the campus came from, the pool and the run's status."""
    return {
        **asdict(result.config),
        "version": __version__,
        "campus_source": campus.source,
        "campus_name": campus.name,
        "operators": list(pool.ids),
        "assignment": pool.assignment,
        "wall_s": round(result.wall_s, 3),
        "status": result.status,
        "episodes_done": result.episodes_done,
        **({"world": result.world} if result.world else {}),
    }


def _world_lines(world: dict[str, object]) -> list[str]:
    """What ``summary.md`` says about agent processes (nothing for a run of agents in process)."""
    if not world:
        return []
    procs = world.get("agent_processes", {})
    lost = world.get("agents_lost", [])
    return [
        f"agent processes: {len(procs) if isinstance(procs, dict) else 0}; actions missing at the step deadline "
        f"(the robot waited): {world.get('missed_actions', 0)}; processes that left: "
        f"{', '.join(map(str, lost)) if isinstance(lost, list) and lost else 'none'}",
    ]


def write_summary(result: RunResult, campus: Campus, pool: OperatorPool, out: Path) -> None:
    """Write ``config.json``, ``operators.csv``, ``summary.md`` and the plots for the episodes finished."""
    write_config(out, config_body(result, campus, pool))
    write_csv(out / "operators.csv", CONSISTENCY_COLUMNS, result.consistency)
    if result.metrics:
        plot_run(out / "metrics.csv", out / "discoveries.csv", out, out / "baselines.csv")
    robots = robot_summary(result.metrics, result.discoveries) if result.metrics else []
    table = format_tables(robots, result.operators, baseline_summary(result.baselines))
    run = result.config
    timeouts = sum(int(str(m.get("timeouts", 0))) for m in result.metrics)
    outage = sum(int(str(m.get("outage_steps", 0))) for m in result.metrics)
    status = result.status
    if status != "complete":
        status = f"stopped after {result.episodes_done} episodes: {status}"
    summary = [
        f"# multicas run: {campus.name}, {run.robots} robot(s), {result.episodes_done} of {run.episodes} episodes",
        "",
        f"seed {run.seed}, pool `{run.pool}` ({', '.join(pool.ids)}, {pool.assignment}), discovery "
        f"{run.discovery}, profile {run.profile}, transport {run.transport}, {result.wall_s:.1f} s",
        "",
        f"status: {status}",
        f"feedback requests without an answer (timeouts, errors): {timeouts}; robot-steps during an operator "
        f"outage: {outage}",
        *_world_lines(result.world),
        "",
        "```",
        table,
        "```",
        "",
        "Regret = what the plan a robot starts an episode with costs under the operators' true feedback, relative",
        "to the optimum (0 = it knows its competence); LO obstacle = the share of door and crosswalk states (those",
        "a robot can be in) where it would use its competence level for the obstacle action; LO all = the paper's",
        "level-optimality over all obstacle states, kept for comparison: it scores the level of whatever action",
        "the plan picks, and moves and waits are always competent, so a robot that never learns scores well on it",
        "(see the baselines). 'end' = the mean of each robot's last 10 episodes; cost err = mean |incurred -",
        "expected| / expected over them. Plots: regret.png, level_optimality.png, signals.png.",
        "",
        f"## Operators (estimated from the records; operator model {run.operator_model})",
        "",
        "```",
        format_consistency(result.consistency, result.pool_alpha),
        "```",
        "",
        "noise est. = share of an operator's answers contradicting its own majority in a context (action, every",
        "sensed feature, level); agreement = Krippendorff's alpha over pairs of answers by this and another operator",
        "in the same context; type = the most likely latent type (mixture model only). operators.csv has them all.",
    ]
    (out / "summary.md").write_text("\n".join(summary) + "\n", encoding="utf-8")
