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
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def robot_summary(
    metrics: Sequence[Mapping[str, object]], discoveries: Sequence[Mapping[str, object]], tail: int = 10
) -> list[dict[str, object]]:
    """Per robot: final level-optimality, signals, features discovered and when, cost error (last ``tail`` eps)."""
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
                "lo_first": _f(rows[0]["level_optimality_all"]),
                "lo_final": _f(rows[-1]["level_optimality_all"]),
                "lo_visited_final": _f(rows[-1]["level_optimality_visited"]),
                "signals": int(_f(rows[-1]["signals_cumulative"])),
                "discovered": ", ".join(found) or "-",
                "cost_error": float(err),
                "wait_steps": int(sum(_f(m.get("operator_wait_steps", 0)) for m in rows)),
            }
        )
    return out


def _pct(x: float) -> str:
    return "   n/a" if math.isnan(x) else f"{100 * x:5.1f}%"


def format_tables(robots: Sequence[Mapping[str, object]], operators: Mapping[str, Mapping[str, float]]) -> str:
    """The summary table printed at the end of a run (plain text, aligned)."""
    lines = [
        f"{'robot':<9} {'LO all (first -> final)':>24} {'LO visited':>10} {'signals':>8} {'cost err':>8} "
        f"{'waits':>6}  features discovered (@episode)",
    ]
    for r in robots:
        lines.append(
            f"{r['robot']:<9} {_pct(_f(r['lo_first'])):>11} -> {_pct(_f(r['lo_final'])):<9} "
            f"{_pct(_f(r['lo_visited_final'])):>10} {r['signals']:>8} {_pct(_f(r['cost_error'])):>8} "
            f"{r['wait_steps']:>6}  {r['discovered']}"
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


def plot_run(metrics_csv: Path, discoveries_csv: Path | None, out_dir: Path) -> list[Path]:
    """Draw ``level_optimality.png`` and ``signals.png`` from the CSV files of a run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_csv(metrics_csv)
    disc = read_csv(discoveries_csv) if discoveries_csv and discoveries_csv.exists() else []
    robots = sorted({r["robot"] for r in rows}, key=lambda r: (len(r), r))
    episodes = sorted({int(r["episode"]) for r in rows})
    paths = []

    fig, ax = plt.subplots(figsize=(7, 4))
    for key, label in (("level_optimality_all", "all obstacle states"), ("level_optimality_visited", "visited")):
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
