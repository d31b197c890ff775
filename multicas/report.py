"""Run outputs: CSV files, the summary table, and plots redrawn from the CSVs."""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[Mapping[str, object]]) -> None:
    """Write ``rows`` with exactly ``columns`` (floats rounded to 6 decimals)."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})


def read_csv(path: Path) -> list[dict[str, str]]:
    """Read a CSV written by :func:`write_csv`."""
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def nanmean(values: np.ndarray, axis: int | None = None) -> np.ndarray:
    """Mean ignoring NaN; an all-NaN slice gives NaN without a warning."""
    values = np.asarray(values, dtype=float)
    count = np.sum(~np.isnan(values), axis=axis)
    total = np.nansum(values, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _f(value: object) -> float:
    """A metrics value (a number, or a CSV cell) as a float; NaN for anything else."""
    if isinstance(value, int | float | np.number):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return math.nan
    return math.nan


def _tail_mean(rows: Sequence[Mapping[str, object]], key: str, tail: int) -> float:
    return float(nanmean(np.array([_f(m[key]) for m in rows[-tail:]]))) if rows else math.nan


def robot_summary(
    metrics: Sequence[Mapping[str, object]], discoveries: Sequence[Mapping[str, object]], tail: int = 10
) -> list[dict[str, object]]:
    """Per robot: regret and obstacle level-optimality at the start and over the last ``tail`` episodes, the
    paper's level-optimality, signals, the cost error, and the features discovered and when."""
    robots = sorted({str(m["robot"]) for m in metrics}, key=lambda r: (len(r), r))
    out = []
    for robot in robots:
        rows = [m for m in metrics if str(m["robot"]) == robot]
        last = rows[-tail:]
        exp = np.array([_f(m["expected_cost"]) for m in last])
        inc = np.array([_f(m["incurred_cost"]) for m in last])
        with np.errstate(invalid="ignore", divide="ignore"):
            err = float(nanmean(np.abs(inc - exp) / exp)) if len(last) else math.nan
        found = [f"{d['features']}@{d['episode']}" for d in discoveries if str(d["robot"]) in (robot, "shared")]
        out.append(
            {
                "robot": robot,
                "regret_first": _f(rows[0]["policy_regret"]),
                "regret_end": _tail_mean(rows, "policy_regret", tail),
                "lo_obstacle_first": _f(rows[0]["level_optimality_obstacle"]),
                "lo_obstacle_end": _tail_mean(rows, "level_optimality_obstacle", tail),
                "lo_all_end": _tail_mean(rows, "level_optimality_all", tail),
                "signals": int(_f(rows[-1]["signals_cumulative"])),
                "discovered": ", ".join(found) or "-",
                "cost_error": float(err),
                "wait_steps": int(sum(_f(m.get("operator_wait_steps", 0)) for m in rows)),
            }
        )
    return out


def baseline_summary(baselines: Sequence[Mapping[str, object]], tail: int = 10) -> list[dict[str, object]]:
    """Per never-learning baseline: its regret and level-optimality on the robots' last ``tail`` tasks, and
    the oracle's (chi itself: regret 0, level-optimality 1)."""
    out = []
    for name in dict.fromkeys(str(b["baseline"]) for b in baselines):
        rows = [b for b in baselines if str(b["baseline"]) == name]
        by_robot: dict[str, list[Mapping[str, object]]] = {}
        for row in rows:
            by_robot.setdefault(str(row["robot"]), []).append(row)
        last = [r for robot_rows in by_robot.values() for r in robot_rows[-tail:]]
        out.append(
            {
                "baseline": name,
                "regret_end": _tail_mean(last, "policy_regret", len(last)),
                "lo_obstacle_end": _tail_mean(last, "level_optimality_obstacle", len(last)),
                "lo_all_end": _tail_mean(last, "level_optimality_all", len(last)),
            }
        )
    out.append({"baseline": "oracle", "regret_end": 0.0, "lo_obstacle_end": 1.0, "lo_all_end": 1.0})
    return out


def _pct(x: float) -> str:
    return "   n/a" if math.isnan(x) else f"{100 * x:5.1f}%"


def format_tables(
    robots: Sequence[Mapping[str, object]],
    operators: Mapping[str, Mapping[str, float]],
    baselines: Sequence[Mapping[str, object]] = (),
) -> str:
    """The summary tables printed at the end of a run (plain text, aligned).

    "end" is the mean over each robot's last 10 episodes; regret is what the plan a robot starts an episode
    with costs under the truth, relative to the optimum; LO obstacle is the share of door and crosswalk
    states where the robot would use its competence level for the obstacle action; LO all is the paper's
    level-optimality (it also credits routing around an obstacle, so a robot that never learns scores well).
    """
    lines = [
        f"{'robot':<9} {'regret (first -> end)':>23} {'LO obstacle (first -> end)':>28} {'LO all':>7} "
        f"{'signals':>8} {'cost err':>8} {'waits':>6}  features discovered (@episode)",
    ]
    for r in robots:
        lines.append(
            f"{r['robot']:<9} {_pct(_f(r['regret_first'])):>10} -> {_pct(_f(r['regret_end'])):<9} "
            f"{_pct(_f(r['lo_obstacle_first'])):>13} -> {_pct(_f(r['lo_obstacle_end'])):<10} "
            f"{_pct(_f(r['lo_all_end'])):>7} {r['signals']:>8} {_pct(_f(r['cost_error'])):>8} "
            f"{r['wait_steps']:>6}  {r['discovered']}"
        )
    if baselines:
        lines.append("")
        lines.append(f"{'baseline (never learns)':<24} {'regret end':>11} {'LO obstacle end':>16} {'LO all end':>11}")
        for b in baselines:
            lines.append(
                f"{b['baseline']:<24} {_pct(_f(b['regret_end'])):>11} {_pct(_f(b['lo_obstacle_end'])):>16} "
                f"{_pct(_f(b['lo_all_end'])):>11}"
            )
    if operators:
        lines.append("")
        lines.append(f"{'operator':<14} {'answered':>9} {'busy refusals':>14} {'timeouts':>9} {'mean wait':>10}")
        for op, s in operators.items():
            answered = float(s.get("answered", 0))
            mean_wait = float(s.get("wait_steps", 0)) / answered if answered else 0.0
            lines.append(
                f"{op:<14} {int(answered):>9} {int(s.get('busy_refusals', 0)):>14} {int(s.get('timeouts', 0)):>9} "
                f"{mean_wait:>10.2f}"
            )
    return "\n".join(lines)


def plot_run(
    metrics_csv: Path, discoveries_csv: Path | None, out_dir: Path, baselines_csv: Path | None = None
) -> list[Path]:
    """Draw ``regret.png``, ``level_optimality.png`` and ``signals.png`` from the CSV files of a run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_csv(metrics_csv)
    disc = read_csv(discoveries_csv) if discoveries_csv and discoveries_csv.exists() else []
    robots = sorted({r["robot"] for r in rows}, key=lambda r: (len(r), r))
    episodes = sorted({int(r["episode"]) for r in rows})
    paths = []

    base = read_csv(baselines_csv) if baselines_csv and baselines_csv.exists() else []
    fig, ax = plt.subplots(figsize=(7, 4))
    regret = np.array([[_f(r["policy_regret"]) for r in rows if int(r["episode"]) == e] for e in episodes])
    ax.plot(episodes, 100 * nanmean(regret, axis=1), label=f"learning (mean of {len(robots)} robots)")
    for name in dict.fromkeys(b["baseline"] for b in base):
        values = np.array(
            [
                [_f(b["policy_regret"]) for b in base if b["baseline"] == name and int(b["episode"]) == e]
                for e in episodes
            ]
        )
        ax.plot(episodes, 100 * nanmean(values, axis=1), ls="--", lw=0.9, label=f"baseline {name} (never learns)")
    ax.axhline(0, color="black", lw=0.6)
    ax.set(xlabel="episode", ylabel="policy regret (%)", title="Policy regret under the true feedback")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "regret.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for key, label in (
        ("level_optimality_obstacle", "obstacle action (occurring states)"),
        ("level_optimality_all", "paper: all obstacle states"),
        ("level_optimality_visited", "paper: visited"),
    ):
        values = np.array([[_f(r[key]) for r in rows if int(r["episode"]) == e] for e in episodes])
        mean = nanmean(values, axis=1)
        ax.plot(episodes, 100 * mean, label=f"{label} (mean of {len(robots)} robots)")
    for d in disc:
        ax.axvline(int(d["episode"]) + 1, color="grey", ls="--", lw=0.8)
        ax.text(int(d["episode"]) + 1, 2, d["features"], rotation=90, fontsize=7, color="grey", va="bottom")
    ax.set(xlabel="episode", ylabel="level-optimality (%)", ylim=(0, 102), title="Level-optimality")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "level_optimality.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for robot in robots:
        mine = [r for r in rows if r["robot"] == robot]
        ax.plot([int(r["episode"]) for r in mine], [_f(r["signals_cumulative"]) for r in mine], label=robot)
    ax.set(xlabel="episode", ylabel="cumulative feedback signals", title="Feedback signals")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "signals.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
