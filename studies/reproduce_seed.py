"""Reproduce the seed paper's experiments side by side with the published figures.

Question: does a CAS that discovers missing features (the "modified" CAS, Algorithm 1) become
competent where the "standard" CAS does not, with fewer feedback signals, and do its expected and
incurred costs converge? Set-up as in the paper: one robot, the paper's human (5% noise), the
fixed-task and random-task experiments, modified vs standard, ``trials`` independent seeds, mean +-
standard error; on the reference campus (the original map) and on the project's large campus.

Command: ``multicas study reproduce-seed [--quick] [--trials N] [--episodes N] [--jobs N]``.
Outputs (``runs/reproduce-seed/`` by default): ``raw.csv`` (every run's metrics), ``discoveries.csv``,
``competence_<campus>.png`` (level-optimality over all / visited states per episode with vertical lines
where discriminators were added, cumulative signals), ``cost_<campus>.png`` (percent difference between
incurred and expected cost), and ``summary.md`` (published figures next to ours). ``--plot`` redraws the
figures and the summary from the CSVs without rerunning.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from multicas.report import nanmean, read_csv, write_csv
from multicas.runtime import DISCOVERY_COLUMNS, METRIC_COLUMNS
from studies.common import arg, parse_args

#: The fixed task of the paper's fixed-task experiment on the reference campus (pyCAS: b -> t).
FIXED_TASKS = {"reference": "b:t", "large": "q:i", "small": "a:j"}
CAUSAL = {"door": {"size", "mechanism"}, "crosswalk": {"visibility"}}


@dataclass(frozen=True, slots=True, kw_only=True)
class Args:
    """Arguments of the study (each is a command-line flag)."""

    trials: int = arg(10, "independent seeds per set-up")
    episodes: int = arg(400, "episodes of the random-task experiment")
    fixed_episodes: int = arg(150, "episodes of the fixed-task experiment")
    campuses: str = arg("reference,large", "comma-separated campuses")
    profile: str = arg("counts", "feedback profile: counts or ga2m")
    jobs: int = arg(2, "worker processes")
    out: str = arg("runs/reproduce-seed", "output folder")
    quick: bool = arg(False, "a version of a few seconds for tests: 2 trials, few episodes, the small campus")
    plot: bool = arg(False, "only redraw the figures and the summary from the CSVs in --out")


def _parse(argv: Sequence[str]) -> Args:
    args = parse_args(Args, argv, prog="multicas study reproduce-seed", description=__doc__.split("\n\n")[0])
    if args.quick:
        args = replace(args, trials=2, episodes=40, fixed_episodes=20, campuses="small")
    return args


def _one(job: tuple[str, str, str, int, int, str]) -> tuple[list[dict[str, object]], list[dict[str, object]]]:
    from multicas.runtime import RunConfig, run

    campus, experiment, variant, seed, episodes, profile = job
    config = RunConfig(
        campus=campus,
        pool="paper",
        robots=1,
        episodes=episodes,
        seed=seed,
        discovery="shared" if variant == "modified" else "off",
        profile=profile,
        transport="memory",
        task=FIXED_TASKS.get(campus, "") if experiment == "fixed" else "",
    )
    result = run(config, progress=False, name=f"{campus}-{experiment}-{variant}-{seed}")
    tag = {"campus": campus, "experiment": experiment, "variant": variant, "trial": seed}
    return [{**tag, **m} for m in result.metrics], [{**tag, **d} for d in result.discoveries]


def run_study(args: Args) -> Path:
    """Run every (campus, experiment, variant, trial) and write the raw CSVs."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [
        (
            campus,
            experiment,
            variant,
            trial,
            args.episodes if experiment == "random" else args.fixed_episodes,
            args.profile,
        )
        for campus in args.campuses.split(",")
        for experiment in ("random", "fixed")
        for variant in ("modified", "standard")
        for trial in range(args.trials)
    ]
    raw: list[dict[str, object]] = []
    disc: list[dict[str, object]] = []
    workers = max(1, min(args.jobs, os.cpu_count() or 1))
    if workers == 1:
        results = list(map(_one, jobs))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            results = list(pool.map(_one, jobs))
    for metrics, discoveries in results:
        raw.extend(metrics)
        disc.extend(discoveries)
    tags = ["campus", "experiment", "variant", "trial"]

    write_csv(out / "raw.csv", [*tags, *METRIC_COLUMNS], raw)
    write_csv(out / "discoveries.csv", [*tags, *DISCOVERY_COLUMNS], disc)
    return out


def _mean_se(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over axis 0 (trials), ignoring NaN."""
    mean = nanmean(values, axis=0)
    n = np.sum(~np.isnan(values), axis=0)
    dev = np.where(np.isnan(values), 0.0, values - mean) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        se = np.sqrt(dev.sum(axis=0) / np.maximum(n - 1, 1)) / np.sqrt(np.maximum(n, 1))
    return mean, np.where(n > 1, se, 0.0)


def _series(raw: list[dict[str, str]], campus: str, experiment: str, variant: str, key: str) -> np.ndarray:
    """(trials, episodes) array of ``key``."""
    by_trial: dict[str, dict[int, float]] = defaultdict(dict)
    for r in raw:
        if (r["campus"], r["experiment"], r["variant"]) == (campus, experiment, variant):
            by_trial[r["trial"]][int(r["episode"])] = float(r[key]) if r[key] not in ("", "nan") else math.nan
    if not by_trial:
        return np.zeros((0, 0))
    n_ep = max(max(d) for d in by_trial.values()) + 1
    return np.array([[d.get(e, math.nan) for e in range(n_ep)] for d in by_trial.values()])


def _cost_diff(raw: list[dict[str, str]], campus: str, experiment: str, variant: str) -> np.ndarray:
    inc = _series(raw, campus, experiment, variant, "incurred_cost")
    exp = _series(raw, campus, experiment, variant, "expected_cost")
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * (inc - exp) / exp


def plot_study(out: Path) -> Path:
    """Draw the figures and write summary.md from raw.csv and discoveries.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    raw = read_csv(out / "raw.csv")
    disc = read_csv(out / "discoveries.csv")
    campuses = sorted({r["campus"] for r in raw})
    colours = {"modified": "tab:blue", "standard": "tab:orange"}
    for campus in campuses:
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
        for ax, experiment in zip(axes, ("random", "fixed"), strict=True):
            twin = ax.twinx()
            for variant in ("modified", "standard"):
                for key, style in (("level_optimality_all", "-"), ("level_optimality_visited", ":")):
                    series = _series(raw, campus, experiment, variant, key)
                    if series.size == 0:
                        continue
                    mean, se = _mean_se(100 * series)
                    x = np.arange(len(mean))
                    label = f"{variant}, {'all' if key.endswith('all') else 'visited'} states"
                    ax.plot(x, mean, style, color=colours[variant], label=label)
                    ax.fill_between(x, mean - se, mean + se, color=colours[variant], alpha=0.15)
                signals = _series(raw, campus, experiment, variant, "signals_cumulative")
                if signals.size:
                    mean, _ = _mean_se(signals)
                    twin.plot(
                        np.arange(len(mean)),
                        mean,
                        "--",
                        color=colours[variant],
                        alpha=0.6,
                        label=f"{variant}, cumulative signals",
                    )
            added = [int(d["episode"]) + 1 for d in disc if (d["campus"], d["experiment"]) == (campus, experiment)]
            for e in sorted(set(added)):
                ax.axvline(e, color="grey", lw=0.5, alpha=0.4)
            ax.set(
                title=f"{campus}: {experiment} task{'s' if experiment == 'random' else ''}",
                xlabel="episode",
                ylabel="level-optimality (%)",
                ylim=(0, 102),
            )
            twin.set_ylabel("cumulative feedback signals")
            if experiment == "random":
                ax.legend(loc="lower left", fontsize=7)
                twin.legend(loc="lower right", fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"competence_{campus}.png", dpi=110)
        plt.close(fig)

        fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), sharey=True)
        for ax, experiment in zip(axes, ("random", "fixed"), strict=True):
            for variant in ("modified", "standard"):
                diff = _cost_diff(raw, campus, experiment, variant)
                if diff.size == 0:
                    continue
                mean, se = _mean_se(diff)
                x = np.arange(len(mean))
                ax.plot(x, mean, color=colours[variant], label=variant)
                ax.fill_between(x, mean - se, mean + se, color=colours[variant], alpha=0.15)
            ax.axhline(0, color="black", lw=0.6)
            ax.set(title=f"{campus}: {experiment}", xlabel="episode", ylabel="(incurred - expected) / expected (%)")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"cost_{campus}.png", dpi=110)
        plt.close(fig)
    (out / "summary.md").write_text(summary_markdown(raw, disc), encoding="utf-8")
    return out


def _tail_mean(series: np.ndarray, tail: int = 10) -> tuple[float, float]:
    """Mean and SE over trials of each trial's mean over its last ``tail`` episodes."""
    if series.size == 0:
        return math.nan, math.nan
    per_trial = nanmean(series[:, -tail:], axis=1)
    se = float(np.std(per_trial, ddof=1) / np.sqrt(len(per_trial))) if len(per_trial) > 1 else 0.0
    return float(np.mean(per_trial)), se


def summary_markdown(raw: list[dict[str, str]], disc: list[dict[str, str]]) -> str:
    """The side-by-side table: the published figures next to ours."""
    lines = ["# Reproducing 'Improving Competence for Reliable Autonomy'", ""]
    lines.append("Ours: mean +- standard error over trials; 'end' = mean of the last 10 episodes of each trial.")
    lines.append("LO all / visited = the paper's level-optimality (the level of the action the policy takes);")
    lines.append("LO obstacle action = the level the robot would use for open / cross at every closed door and")
    lines.append("crosswalk (no credit for routing around an obstacle).")
    lines.append("")
    lines.append(
        "| campus | experiment | CAS | LO all: start -> end | LO visited: end | LO obstacle action: end | "
        "signals | cost diff end | features added (trials) |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for campus in sorted({r["campus"] for r in raw}):
        for experiment in ("random", "fixed"):
            for variant in ("modified", "standard"):
                lo = _series(raw, campus, experiment, variant, "level_optimality_all")
                if lo.size == 0:
                    continue
                vis = _series(raw, campus, experiment, variant, "level_optimality_visited")
                act = _series(raw, campus, experiment, variant, "level_optimality_obstacle_action")
                sig = _series(raw, campus, experiment, variant, "signals_cumulative")
                diff = np.abs(_cost_diff(raw, campus, experiment, variant))
                start = float(nanmean(lo[:, 0]))
                end, end_se = _tail_mean(lo)
                vis_end, vis_se = _tail_mean(vis)
                act_end, act_se = _tail_mean(act)
                sig_mean = float(nanmean(sig[:, -1]))
                cost_end, cost_se = _tail_mean(diff)
                added = _added_features(disc, campus, experiment, variant)
                lines.append(
                    f"| {campus} | {experiment} | {variant} "
                    f"| {100 * start:.1f} -> {100 * end:.1f} +- {100 * end_se:.1f} "
                    f"| {100 * vis_end:.1f} +- {100 * vis_se:.1f} | {100 * act_end:.1f} +- {100 * act_se:.1f} "
                    f"| {sig_mean:.0f} | {cost_end:.1f}% +- {cost_se:.1f} "
                    f"| {added} |"
                )
    lines += [
        "",
        "## Published figures (the paper and the pyCAS reference implementation)",
        "",
        "| source | set-up | level-optimality (all obstacle states) | feedback signals |",
        "|---|---|---|---|",
        '| paper, random tasks | modified CAS | "nearly 100%" | fewer than standard |',
        "| paper, fixed task | modified CAS | standard below 40% on visited states, modified 40+ points higher "
        "| 100+ fewer |",
        "| pyCAS Exp 5 (random tasks, 10 trials/episode) | with discovery / without | 79.2 -> 93.9 / 79.2 -> 87.3 "
        "| ? / 695 |",
        "| pyCAS journal Exp 1 (random, 501 episodes) | with / without | 76.9 -> ~91-92.5 / ~76 | 1,690 / 3,459 |",
        "",
        "Expected vs incurred cost, pyCAS Exp 5, last 50 episodes: +6.0% with discovery, +24.8% without.",
        "",
        _targets(raw, disc),
    ]
    return "\n".join(lines) + "\n"


def _added_features(disc: list[dict[str, str]], campus: str, experiment: str, variant: str) -> str:
    per_trial: dict[str, set[str]] = defaultdict(set)
    for d in disc:
        if (d["campus"], d["experiment"], d["variant"]) == (campus, experiment, variant):
            per_trial[d["trial"]].update(f"{d['obstacle']}.{f}" for f in d["features"].split("+"))
    if not per_trial:
        return "none"
    counts: dict[str, int] = defaultdict(int)
    for feats in per_trial.values():
        for f in feats:
            counts[f] += 1
    return ", ".join(f"{f} ({n})" for f, n in sorted(counts.items()))


def _targets(raw: list[dict[str, str]], disc: list[dict[str, str]]) -> str:
    """The issue's targets, checked on the random-task experiment of every campus."""
    lines = ["## Targets (random tasks)", "", "| campus | target | value | met |", "|---|---|---|---|"]
    for campus in sorted({r["campus"] for r in raw}):
        mod = _series(raw, campus, "random", "modified", "level_optimality_all")
        std = _series(raw, campus, "random", "standard", "level_optimality_all")
        if mod.size == 0 or std.size == 0:
            continue
        end, _ = _tail_mean(mod)
        std_start, std_end = float(nanmean(std[:, 0])), _tail_mean(std)[0]
        sig_mod = float(nanmean(_series(raw, campus, "random", "modified", "signals_cumulative")[:, -1]))
        sig_std = float(nanmean(_series(raw, campus, "random", "standard", "signals_cumulative")[:, -1]))
        cost_end, _ = _tail_mean(np.abs(_cost_diff(raw, campus, "random", "modified")))
        trials = sorted({r["trial"] for r in raw if r["campus"] == campus and r["experiment"] == "random"})
        exact = 0
        doors_exact = 0
        distractor = 0
        for t in trials:
            found: dict[str, set[str]] = defaultdict(set)
            for d in disc:
                if (d["campus"], d["experiment"], d["variant"], d["trial"]) == (campus, "random", "modified", t):
                    found[d["obstacle"]].update(d["features"].split("+"))
            exact += all(found.get(k, set()) == v for k, v in CAUSAL.items())
            doors_exact += found.get("door", set()) == CAUSAL["door"]
            distractor += any(found.get(k, set()) - v for k, v in CAUSAL.items())
        rows = [
            ("modified LO all at the end >= 95%", f"{100 * end:.1f}%", end >= 0.95),
            (
                "exactly the causal features added in >= 90% of trials",
                f"{exact}/{len(trials)}",
                exact >= 0.9 * len(trials),
            ),
            (
                "(of which: exactly the door features size + mechanism)",
                f"{doors_exact}/{len(trials)}",
                doors_exact >= 0.9 * len(trials),
            ),
            ("a distractor is never added", f"{distractor}/{len(trials)} trials", distractor == 0),
            (
                "standard CAS within a few points of its start",
                f"{100 * std_start:.1f} -> {100 * std_end:.1f}",
                abs(std_end - std_start) <= 0.05,
            ),
            (
                "modified uses <= 60% of standard's signals",
                f"{sig_mod:.0f} / {sig_std:.0f} = {100 * sig_mod / sig_std if sig_std else math.nan:.0f}%",
                sig_std > 0 and sig_mod <= 0.6 * sig_std,
            ),
            ("final mean |incurred - expected| <= 5% (modified)", f"{cost_end:.1f}%", cost_end <= 5.0),
        ]
        lines += [f"| {campus} | {t} | {v} | {'yes' if ok else 'NO'} |" for t, v, ok in rows]
    return "\n".join(lines)


def main(argv: Sequence[str] = ()) -> int:
    """Entry point of ``multicas study reproduce-seed``."""
    args = _parse(argv)
    out = Path(args.out)
    if not args.plot:
        run_study(args)
    plot_study(out)
    print((out / "summary.md").read_text(encoding="utf-8"))
    print(f"wrote {out}")
    return 0
