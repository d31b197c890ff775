"""Reproduce the seed paper's experiments, measured honestly, next to the never-learning baselines.

Question: does a CAS that discovers missing features (the "modified" CAS, Algorithm 1) become competent
where the "standard" CAS does not, with fewer feedback signals, and do its expected and incurred costs
converge? Set-up as in the paper: one robot, the paper's human (5% noise), the fixed-task and random-task
experiments, the GA2M feedback profile, ``trials`` independent seeds, mean +- standard error; on the
reference campus (the original map) and on the project's large campus. Every learning CAS is shown next to
the never-learning baselines on the same seeds (``level0``: every obstacle to the human; ``initial``: the
initial kappa and the uniform prior; ``oracle``: chi itself), on policy regret and obstacle
level-optimality first and on the paper's level-optimality for comparison.

Command: ``multicas study reproduce-seed [--quick] [--trials N] [--episodes N] [--jobs N]
[--executor dask://HOST:PORT]``.
Outputs (``runs/reproduce-seed/`` by default): ``raw.csv`` (every run's metrics), ``discoveries.csv``,
``summary.json`` (one row per campus x experiment x CAS), ``summary.md`` (the table, the published
figures, the targets), ``competence_<campus>.png`` (obstacle level-optimality and regret per episode,
signals) and ``cost_<campus>.png`` (incurred against expected cost). ``--plot`` redraws the figures and
the summaries from the CSVs without rerunning.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from multicas.campus import load_campus
from multicas.report import read_csv, write_csv
from multicas.runtime import DISCOVERY_COLUMNS, METRIC_COLUMNS
from operators.pool import load_pool
from operators.truth import causal_features
from studies.common import arg, mean_se, number, parse_args, run_jobs, tail_mean, write_json

#: The fixed task of the paper's fixed-task experiment on each campus (pyCAS: b -> t on the reference map).
FIXED_TASKS = {"reference": "b:t", "large": "q:i", "small": "a:j"}
#: Every CAS of the study: the two learning ones, then the never-learning baselines.
VARIANTS: dict[str, dict[str, str]] = {
    "modified": {"discovery": "shared", "learner": "cas"},
    "standard": {"discovery": "off", "learner": "cas"},
    "level0": {"discovery": "off", "learner": "level0"},
    "initial": {"discovery": "off", "learner": "initial"},
    "oracle": {"discovery": "off", "learner": "oracle"},
}
LEARNING = ("modified", "standard")
TAGS = ["campus", "experiment", "variant", "trial"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Args:
    """Arguments of the study (each is a command-line flag)."""

    trials: int = arg(10, "independent seeds per set-up")
    episodes: int = arg(400, "episodes of the random-task experiment")
    fixed_episodes: int = arg(150, "episodes of the fixed-task experiment")
    campuses: str = arg("reference,large", "comma-separated campuses")
    pool: str = arg("paper", "operator pool: the paper's human (paper), default, or a pool TOML file")
    profile: str = arg("ga2m", "feedback profile: ga2m (the paper's) or counts")
    explore: str = arg("directed", "exploration of the learning CAS: directed, optimistic, bounds or off (the paper)")
    checkpoint_every: int = arg(50, "random tasks: score the mean regret over every task every N episodes")
    jobs: int = arg(2, "worker processes")
    executor: str = arg("", "where trials run: empty = --jobs local processes; dask://HOST:PORT = a Dask cluster")
    out: str = arg("runs/reproduce-seed", "output folder")
    quick: bool = arg(False, "a version of under a minute for tests: 2 trials, few episodes, the small campus")
    plot: bool = arg(False, "only redraw the figures and the summaries from the CSVs in --out")


def _parse(argv: Sequence[str]) -> Args:
    args = parse_args(Args, argv, prog="multicas study reproduce-seed", description=__doc__.split("\n\n")[0])
    if args.quick:
        args = replace(args, trials=2, episodes=30, fixed_episodes=15, campuses="small", checkpoint_every=10)
    return args


Job = tuple[str, str, str, int, int, Args]


def _one(job: Job) -> tuple[list[dict[str, object]], list[dict[str, object]]]:
    from multicas.runtime import RunConfig, run

    campus, experiment, variant, seed, episodes, args = job
    config = RunConfig(
        campus=campus,
        pool=args.pool,
        robots=1,
        episodes=episodes,
        seed=seed,
        profile=args.profile,
        explore=args.explore,
        transport="memory",
        task=FIXED_TASKS.get(campus, "") if experiment == "fixed" else "",
        checkpoint_every=args.checkpoint_every if experiment == "random" else 0,
        discovery=VARIANTS[variant]["discovery"],
        learner=VARIANTS[variant]["learner"],
        ga2m_search=True,  # the paper grid-searched its GAM
    )
    result = run(config, progress=False, name=f"{campus}-{experiment}-{variant}-{seed}")
    tag = {"campus": campus, "experiment": experiment, "variant": variant, "trial": seed}
    return [{**tag, **m} for m in result.metrics], [{**tag, **d} for d in result.discoveries]


def run_study(args: Args) -> Path:
    """Run every (campus, experiment, variant, trial) and write the raw CSVs and the study's settings."""
    for campus in args.campuses.split(","):  # a broken campus or pool fails here, before any trial runs
        load_pool(args.pool, load_campus(campus))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs: list[Job] = [
        (campus, experiment, variant, trial, args.episodes if experiment == "random" else args.fixed_episodes, args)
        for campus in args.campuses.split(",")
        for experiment in ("random", "fixed")
        for variant in VARIANTS
        for trial in range(args.trials)
    ]
    raw: list[dict[str, object]] = []
    disc: list[dict[str, object]] = []
    for metrics, discoveries in run_jobs(_one, jobs, args.jobs, args.executor):
        raw.extend(metrics)
        disc.extend(discoveries)
    write_csv(out / "raw.csv", [*TAGS, *METRIC_COLUMNS], raw)
    write_csv(out / "discoveries.csv", [*TAGS, *DISCOVERY_COLUMNS], disc)
    (out / "study.json").write_text(json.dumps(asdict(args), indent=1) + "\n", encoding="utf-8")
    return out


def _series(raw: list[dict[str, str]], campus: str, experiment: str, variant: str, key: str) -> np.ndarray:
    """(trials, episodes) array of ``key``."""
    by_trial: dict[str, dict[int, float]] = defaultdict(dict)
    for r in raw:
        if (r["campus"], r["experiment"], r["variant"]) == (campus, experiment, variant):
            by_trial[r["trial"]][int(r["episode"])] = number(r[key])
    if not by_trial:
        return np.zeros((0, 0))
    n_ep = max(max(d) for d in by_trial.values()) + 1
    return np.array([[d.get(e, math.nan) for e in range(n_ep)] for d in by_trial.values()])


def _cost_diff(raw: list[dict[str, str]], campus: str, experiment: str, variant: str) -> np.ndarray:
    inc = _series(raw, campus, experiment, variant, "incurred_cost")
    exp = _series(raw, campus, experiment, variant, "expected_cost")
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * (inc - exp) / exp


def _last_checkpoint(series: np.ndarray) -> tuple[float, float]:
    """Mean and SE over trials of each trial's last non-NaN value (checkpoint columns are sparse)."""
    last = [row[~np.isnan(row)][-1] for row in series if (~np.isnan(row)).any()]
    if not last:
        return math.nan, math.nan
    se = float(np.std(last, ddof=1) / np.sqrt(len(last))) if len(last) > 1 else 0.0
    return float(np.mean(last)), se


def _found(
    disc: list[dict[str, str]], campus: str, experiment: str, variant: str
) -> tuple[dict[str, dict[str, set[str]]], dict[str, dict[str, set[str]]]]:
    """Per trial: the features each obstacle kind ever gained, and those it ended with (a later discovery
    can make an earlier one redundant: its ``removed`` column)."""
    ever: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    end: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    for d in sorted(disc, key=lambda d: int(d["episode"])):
        if (d["campus"], d["experiment"], d["variant"]) == (campus, experiment, variant):
            added = set(d["features"].split("+"))
            ever[d["trial"]][d["obstacle"]] |= added
            kept = end[d["trial"]][d["obstacle"]]
            kept |= added
            kept -= set(filter(None, d.get("removed", "").split("+")))
    return ever, end


def summary_rows(
    raw: list[dict[str, str]], disc: list[dict[str, str]], profile: str, pool: str = "paper"
) -> list[dict[str, object]]:
    """One row per campus x experiment x CAS (the rows of ``summary.json``); the causal set is ``pool``'s."""
    rows: list[dict[str, object]] = []
    for campus in sorted({r["campus"] for r in raw}):
        loaded = load_campus(campus)
        causal = causal_features(load_pool(pool, loaded), loaded)
        for experiment in ("random", "fixed"):
            for variant in VARIANTS:
                lo = _series(raw, campus, experiment, variant, "level_optimality_all")
                if lo.size == 0:
                    continue
                regret, regret_se = tail_mean(_series(raw, campus, experiment, variant, "policy_regret"))
                obstacle, obstacle_se = tail_mean(
                    _series(raw, campus, experiment, variant, "level_optimality_obstacle")
                )
                tasks, tasks_se = _last_checkpoint(_series(raw, campus, experiment, variant, "policy_regret_tasks"))
                lo_end, lo_se = tail_mean(lo)
                signals, signals_se = tail_mean(
                    _series(raw, campus, experiment, variant, "signals_cumulative")[:, -1:], tail=1
                )
                cost, cost_se = tail_mean(np.abs(_cost_diff(raw, campus, experiment, variant)) / 100.0)
                ever, end = _found(disc, campus, experiment, variant)
                n = lo.shape[0]
                exact = sum(all(end[t].get(k, set()) == set(v) for k, v in causal.items()) for t in end)
                distractor = sum(any(ever[t].get(k, set()) - set(v) for k, v in causal.items()) for t in ever)
                distractor_end = sum(any(end[t].get(k, set()) - set(v) for k, v in causal.items()) for t in end)
                rows.append(
                    {
                        "campus": campus,
                        "experiment": experiment,
                        "cas": variant,
                        "profile": profile if variant in LEARNING else "none",
                        "pool": pool,
                        "trials": n,
                        "regret_end": regret,
                        "regret_end_se": regret_se,
                        "regret_tasks_end": tasks,
                        "regret_tasks_end_se": tasks_se,
                        "lo_obstacle_end": obstacle,
                        "lo_obstacle_end_se": obstacle_se,
                        "lo_all_start": float(np.nanmean(lo[:, 0])),
                        "lo_all_end": lo_end,
                        "lo_all_end_se": lo_se,
                        "signals": signals,
                        "signals_se": signals_se,
                        "cost_error_end": cost,
                        "cost_error_end_se": cost_se,
                        "causal_trials": exact if variant == "modified" else 0,
                        "distractor_trials": distractor,
                        "distractor_trials_end": distractor_end,
                        "causal_set": "; ".join(f"{k}: {'+'.join(sorted(v)) or '-'}" for k, v in causal.items()),
                    }
                )
    return rows


def _num(value: object) -> float:
    """A summary value as a float (NaN for anything that is not a number)."""
    return float(value) if isinstance(value, int | float) else math.nan


def _pm(mean: object, se: object, scale: float = 100.0, digits: int = 1) -> str:
    m, s = _num(mean), _num(se)
    return "n/a" if math.isnan(m) else f"{scale * m:.{digits}f} +- {scale * s:.{digits}f}"


def summary_markdown(rows: list[dict[str, object]], pool: str = "paper") -> str:
    """The table (ours, with the baselines), the published figures, and the targets."""
    lines = [
        "# Reproducing 'Improving Competence for Reliable Autonomy'",
        "",
        "Mean +- standard error over trials; 'end' = the mean of each trial's last 10 episodes. Regret = what the",
        "plan the robot starts an episode with costs under the human's true feedback, relative to the optimum (%);",
        "regret (all tasks) = its mean over every start and goal at the last checkpoint; LO obstacle = the share of",
        "door and crosswalk states a robot can be in where it would use its competence level for the obstacle",
        "action (%). LO all is the paper's level-optimality (%), kept for comparison: it scores the level of",
        "whatever action the plan picks, and moves and waits are always competent, so a robot that hands every",
        "obstacle to the human and never learns (level0) scores high on it.",
        "",
        "| campus | experiment | CAS | profile | regret end | regret (all tasks) | LO obstacle end | "
        "LO all: start -> end | signals | cost error end | exactly causal / distractor ever / at the end (trials) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        found = (
            f"{r['causal_trials']} / {r['distractor_trials']} / {r['distractor_trials_end']} of {r['trials']}"
            if r["cas"] in LEARNING
            else "-"
        )
        lines.append(
            f"| {r['campus']} | {r['experiment']} | {r['cas']} | {r['profile']} "
            f"| {_pm(r['regret_end'], r['regret_end_se'])} "
            f"| {_pm(r['regret_tasks_end'], r['regret_tasks_end_se'])} "
            f"| {_pm(r['lo_obstacle_end'], r['lo_obstacle_end_se'])} "
            f"| {100 * _num(r['lo_all_start']):.1f} -> {_pm(r['lo_all_end'], r['lo_all_end_se'])} "
            f"| {_pm(r['signals'], r['signals_se'], 1.0, 0)} | {_pm(r['cost_error_end'], r['cost_error_end_se'])} "
            f"| {found} |"
        )
    lines += [
        "",
        f"Causal features (from the pool file `{pool}`, the features its rules use that the robot starts without): "
        + (str(rows[0]["causal_set"]) if rows else "-"),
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
        _targets(rows),
    ]
    return "\n".join(lines) + "\n"


def _targets(rows: list[dict[str, object]]) -> str:
    """The targets of the random-task experiment, checked on every campus."""
    lines = ["## Targets (random tasks)", "", "| campus | target | value | met |", "|---|---|---|---|"]
    for campus in sorted({str(r["campus"]) for r in rows}):
        by = {str(r["cas"]): r for r in rows if r["campus"] == campus and r["experiment"] == "random"}
        if "modified" not in by or "standard" not in by:
            continue
        mod, std = by["modified"], by["standard"]

        def f(row: dict[str, object], key: str) -> float:
            return _num(row[key])

        best_baseline_regret = min(f(by[b], "regret_end") for b in ("level0", "initial") if b in by)
        best_baseline_lo = max(f(by[b], "lo_obstacle_end") for b in ("level0", "initial") if b in by)
        checks = [
            (
                "exactly the causal features in >= 9 of 10 trials",
                f"{mod['causal_trials']}/{mod['trials']}",
                int(str(mod["causal_trials"])) >= 0.9 * int(str(mod["trials"])),
            ),
            (
                "no distractor trial (none ever added)",
                f"{mod['distractor_trials']}/{mod['trials']}",
                mod["distractor_trials"] == 0,
            ),
            (
                "no trial ends with a distractor",
                f"{mod['distractor_trials_end']}/{mod['trials']}",
                mod["distractor_trials_end"] == 0,
            ),
            ("modified regret_end <= 2%", f"{100 * f(mod, 'regret_end'):.1f}%", f(mod, "regret_end") <= 0.02),
            (
                "modified regret_end <= 1/5 of standard's",
                f"{100 * f(mod, 'regret_end'):.1f}% vs {100 * f(std, 'regret_end'):.1f}%",
                f(mod, "regret_end") <= f(std, "regret_end") / 5,
            ),
            (
                "modified lo_obstacle_end >= 95%",
                f"{100 * f(mod, 'lo_obstacle_end'):.1f}%",
                f(mod, "lo_obstacle_end") >= 0.95,
            ),
            (
                "modified signals <= 40% of standard's",
                f"{f(mod, 'signals'):.0f} / {f(std, 'signals'):.0f}",
                f(mod, "signals") <= 0.4 * f(std, "signals"),
            ),
            (
                "modified beats the never-learning baselines on regret",
                f"{100 * f(mod, 'regret_end'):.1f}% vs best {100 * best_baseline_regret:.1f}%",
                f(mod, "regret_end") < best_baseline_regret,
            ),
            (
                "modified beats the never-learning baselines on LO obstacle",
                f"{100 * f(mod, 'lo_obstacle_end'):.1f}% vs best {100 * best_baseline_lo:.1f}%",
                f(mod, "lo_obstacle_end") > best_baseline_lo,
            ),
        ]
        lines += [f"| {campus} | {t} | {v} | {'yes' if ok else 'NO'} |" for t, v, ok in checks]
    return "\n".join(lines)


def plot_study(out: Path) -> Path:
    """Draw the figures and write summary.json and summary.md from raw.csv and discoveries.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    raw = read_csv(out / "raw.csv")
    disc = read_csv(out / "discoveries.csv")
    settings = json.loads((out / "study.json").read_text(encoding="utf-8")) if (out / "study.json").exists() else {}
    colours = {"modified": "tab:blue", "standard": "tab:orange", "level0": "tab:grey", "initial": "tab:brown"}
    for campus in sorted({r["campus"] for r in raw}):
        fig, axes = plt.subplots(2, 2, figsize=(12, 7.5), sharex="col")
        for col, experiment in enumerate(("random", "fixed")):
            top, bottom = axes[0, col], axes[1, col]
            twin = top.twinx()
            for variant, colour in colours.items():
                for ax, key in ((top, "level_optimality_obstacle"), (bottom, "policy_regret")):
                    series = _series(raw, campus, experiment, variant, key)
                    if series.size == 0:
                        continue
                    mean, se = mean_se(100 * series)
                    x = np.arange(len(mean))
                    style = "-" if variant in LEARNING else "--"
                    ax.plot(x, mean, style, color=colour, label=variant)
                    ax.fill_between(x, mean - se, mean + se, color=colour, alpha=0.15)
                if variant in LEARNING:
                    signals = _series(raw, campus, experiment, variant, "signals_cumulative")
                    if signals.size:
                        twin.plot(np.arange(signals.shape[1]), mean_se(signals)[0], ":", color=colour, alpha=0.7)
            for e in sorted(
                {int(d["episode"]) + 1 for d in disc if (d["campus"], d["experiment"]) == (campus, experiment)}
            ):
                top.axvline(e, color="grey", lw=0.5, alpha=0.3)
            top.set(
                title=f"{campus}: {experiment} task{'s' if experiment == 'random' else ''}",
                ylabel="LO obstacle (%)",
                ylim=(0, 102),
            )
            twin.set_ylabel("cumulative signals (dotted)")
            bottom.set(xlabel="episode", ylabel="policy regret (%)")
            bottom.set_yscale("symlog", linthresh=10)
            bottom.set_ylim(bottom=0)
            top.legend(loc="lower right", fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"competence_{campus}.png", dpi=110)
        plt.close(fig)

        fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), sharey=True)
        for ax, experiment in zip(axes, ("random", "fixed"), strict=True):
            for variant in LEARNING:
                diff = _cost_diff(raw, campus, experiment, variant)
                if diff.size == 0:
                    continue
                mean, se = mean_se(diff)
                x = np.arange(len(mean))
                ax.plot(x, mean, color=colours[variant], label=variant)
                ax.fill_between(x, mean - se, mean + se, color=colours[variant], alpha=0.15)
            ax.axhline(0, color="black", lw=0.6)
            ax.set(title=f"{campus}: {experiment}", xlabel="episode", ylabel="(incurred - expected) / expected (%)")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"cost_{campus}.png", dpi=110)
        plt.close(fig)
    pool = str(settings.get("pool", "paper"))
    rows = summary_rows(raw, disc, str(settings.get("profile", "ga2m")), pool)
    write_json(out / "summary.json", rows)
    (out / "summary.md").write_text(summary_markdown(rows, pool), encoding="utf-8")
    return out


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
