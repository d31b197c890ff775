"""Shared against per-robot competence: does a fleet that pools its feedback need fewer signals per robot?

Set-up: ``campus`` with the operator pool ``pool``, ``robots`` robots (a list), ``episodes`` episodes, the
feedback profile ``profile``, every combination of competence (``shared``: one fleet-wide lambda from
every robot's records; ``per-robot``: each robot's own records) and discovery (``shared`` service or
``per-robot`` engines), ``trials`` seeds. Seed ``t`` is the same for every condition (the same tasks and
the same operators' randomness), so conditions are compared pair-wise; the never-learning baselines
(level 0 everywhere, the initial kappa) are scored on the same tasks. Every trial runs in memory under its
own run id (``svp-r<robots>-<competence>-<discovery>-t<trial>``, the prefix of its keys).

Measured per robot, then per fleet (mean over its robots) and over trials (mean +- standard error):
obstacle level-optimality and policy regret against the signals the robot received; the signals a robot
needed before it first planned at >= 90% obstacle level-optimality (``signals_to_90_per_robot``, over the
robots that got there; ``reached_90`` is the share that did) and the same at ``--lo-level``; regret and
level-optimality over the last 10 episodes; return on human effort (``rohe``: successful deliveries per
human answer); the features discovered, in how many trials and after which episode.

Command: ``multicas study shared-vs-per-robot [--quick] [--trials N] [--episodes N] [--robots 1,2,4]
[--jobs N] [--executor dask://HOST:PORT]``. Outputs (``runs/shared-vs-per-robot/``): ``raw.csv`` (one row
per run, robot and episode), ``discoveries.csv``, ``baselines.csv``, ``summary.json``, ``summary.md`` (the
table and the target), ``signals.png`` and ``competence.png``; ``--plot`` redraws them from the CSVs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from itertools import product
from pathlib import Path

import numpy as np

from multicas.errors import ConfigError
from multicas.report import read_csv, write_csv
from studies.common import arg, mean_se, number, parse_args, run_jobs, tail_mean, write_json

MODES = ("shared", "per-robot")
BASELINES = ("level0", "initial")
KEY = ("robots", "competence", "discovery")
RAW = [*KEY, "trial", "robot", "episode", "policy_regret", "lo_obstacle", "signals", "signals_cumulative"]
RAW += ["reached_goal"]
DISCOVERIES = [*KEY, "trial", "scope", "episode", "features"]
BASELINE_RAW = ["robots", "trial", "baseline", "episode", "policy_regret", "lo_obstacle"]
TAIL = 10


@dataclass(frozen=True, slots=True, kw_only=True)
class Args:
    """Arguments of the study (each is a command-line flag)."""

    robots: str = arg("1,2,4,8,16", "fleet sizes, comma separated")
    competence: str = arg("shared,per-robot", "competence modes, comma separated")
    discovery: str = arg("shared,per-robot", "discovery modes, comma separated")
    trials: int = arg(10, "independent seeds per condition")
    episodes: int = arg(40, "episodes per run")
    campus: str = arg("reference", "campus of every run (it needs an office per robot)")
    pool: str = arg("paper", "operator pool of every run")
    profile: str = arg("counts", "feedback profile: counts or ga2m")
    lo_level: float = arg(0.6, "a second obstacle level-optimality whose signals are reported")
    jobs: int = arg(2, "worker processes")
    executor: str = arg("", "where trials run: empty = --jobs local processes; dask://HOST:PORT = a Dask cluster")
    out: str = arg("runs/shared-vs-per-robot", "output folder")
    quick: bool = arg(
        False, "a version of under a minute for tests: robots 1 and 3, 1 trial, 6 episodes, the small campus"
    )
    plot: bool = arg(False, "only redraw the figures and the summaries from the CSVs in --out")


def _list(text: str, allowed: Sequence[str] | None, flag: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in items if (allowed is not None and t not in allowed) or (allowed is None and not t.isdigit())]
    if not items or bad:
        raise ConfigError(f"{flag}: expected a comma-separated list of {', '.join(allowed or ('integers',))}")
    return items


def conditions(args: Args) -> list[tuple[int, str, str]]:
    """Every (robots, competence, discovery) of the study."""
    robots = [int(r) for r in _list(args.robots, None, "--robots")]
    return list(
        product(robots, _list(args.competence, MODES, "--competence"), _list(args.discovery, MODES, "--discovery"))
    )


Job = tuple[int, str, str, int, Args, bool]
Rows = list[dict[str, object]]


def _one(job: Job) -> tuple[Rows, Rows, Rows]:
    """One run: its per-robot metrics, its discoveries and (if asked) its baselines' scores."""
    from multicas.runtime import RunConfig, run

    robots, competence, discovery, trial, args, with_baselines = job
    config = RunConfig(
        campus=args.campus,
        pool=args.pool,
        robots=robots,
        episodes=args.episodes,
        seed=trial,
        discovery=discovery,
        competence=competence,
        profile=args.profile,
        transport="memory",
    )
    result = run(config, progress=False, name=f"svp-r{robots}-{competence}-{discovery}-t{trial}")
    key = {"robots": robots, "competence": competence, "discovery": discovery, "trial": trial}
    raw: Rows = [
        {
            **key,
            "robot": m["robot"],
            "episode": m["episode"],
            "policy_regret": m["policy_regret"],
            "lo_obstacle": m["level_optimality_obstacle"],
            "signals": m["signals"],
            "signals_cumulative": m["signals_cumulative"],
            "reached_goal": m["reached_goal"],
        }
        for m in result.metrics
    ]
    found: Rows = [
        {**key, "scope": d["robot"], "episode": d["episode"], "features": d["features"]} for d in result.discoveries
    ]
    base: Rows = []
    if with_baselines:
        for name in BASELINES:
            for episode in range(args.episodes):
                sel = [b for b in result.baselines if b["baseline"] == name and b["episode"] == episode]
                base.append(
                    {
                        "robots": robots,
                        "trial": trial,
                        "baseline": name,
                        "episode": episode,
                        "policy_regret": float(np.mean([float(str(b["policy_regret"])) for b in sel])),
                        "lo_obstacle": float(np.mean([float(str(b["level_optimality_obstacle"])) for b in sel])),
                    }
                )
    return raw, found, base


def run_study(args: Args) -> Path:
    """Run every condition and trial; write the CSVs and the study's settings."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    conds = conditions(args)
    first: dict[int, tuple[int, str, str]] = {}
    for c in conds:
        first.setdefault(c[0], c)
    jobs: list[Job] = [(*c, t, args, first[c[0]] == c) for c in conds for t in range(args.trials)]
    raw: Rows = []
    found: Rows = []
    base: Rows = []
    for r, f, b in run_jobs(_one, jobs, args.jobs, args.executor):
        raw += r
        found += f
        base += b
    write_csv(out / "raw.csv", RAW, raw)
    write_csv(out / "discoveries.csv", DISCOVERIES, found)
    write_csv(out / "baselines.csv", BASELINE_RAW, base)
    (out / "study.json").write_text(json.dumps(asdict(args), indent=1) + "\n", encoding="utf-8")
    return out


def _signals_to(robot_rows: list[dict[str, str]], level: float) -> float:
    """Signals a robot had received before its first plan at >= ``level`` obstacle LO (NaN: never)."""
    before = 0.0
    for r in sorted(robot_rows, key=lambda r: int(r["episode"])):
        if number(r["lo_obstacle"]) >= level - 1e-12:
            return before
        before = number(r["signals_cumulative"])
    return math.nan


def _fleet_series(rows: list[dict[str, str]], metric: str, episodes: int) -> np.ndarray:
    """(trials, episodes) of the fleet's mean ``metric`` per episode."""
    trials = sorted({int(r["trial"]) for r in rows})
    out = np.full((len(trials), episodes), math.nan)
    for i, t in enumerate(trials):
        for e in range(episodes):
            vals = [number(r[metric]) for r in rows if int(r["trial"]) == t and int(r["episode"]) == e]
            out[i, e] = np.mean(vals) if vals else math.nan
    return out


def _features(found: list[dict[str, str]], trials: int) -> str:
    """``mechanism 10/10 @4.2; size 7/10 @12.0``: trials that added a feature and the mean first episode."""
    firsts: dict[str, dict[int, int]] = {}
    for d in found:
        for f in d["features"].split("+"):
            seen = firsts.setdefault(f, {})
            t, e = int(d["trial"]), int(d["episode"])
            seen[t] = min(seen.get(t, e), e)
    parts = [f"{f} {len(s)}/{trials} @{np.mean(list(s.values())):.1f}" for f, s in sorted(firsts.items())]
    return "; ".join(parts) or "-"


def summary_rows(
    raw: list[dict[str, str]], found: list[dict[str, str]], base: list[dict[str, str]], lo_level: float
) -> Rows:
    """One row per condition (and per baseline and fleet size): the rows of summary.json."""
    rows: Rows = []
    keys = list(dict.fromkeys(tuple(r[k] for k in KEY) for r in raw))
    for key in keys:
        mine = [r for r in raw if tuple(r[k] for k in KEY) == key]
        trials = sorted({int(r["trial"]) for r in mine})
        episodes = 1 + max(int(r["episode"]) for r in mine)
        row: dict[str, object] = {**dict(zip(KEY, key, strict=True)), "trials": len(trials)}
        row["robots"] = int(key[0])
        per_trial: dict[str, list[float]] = {}
        for t in trials:
            runs = [r for r in mine if int(r["trial"]) == t]
            per_robot: dict[str, list[dict[str, str]]] = {}
            for r in runs:
                per_robot.setdefault(r["robot"], []).append(r)
            received = np.array([max(number(r["signals_cumulative"]) for r in v) for v in per_robot.values()])
            for suffix, level in (("90", 0.9), ("lo", lo_level)):
                needed = np.array([_signals_to(v, level) for v in per_robot.values()])
                got = ~np.isnan(needed)
                per_trial.setdefault(f"signals_to_{suffix}_per_robot", []).append(
                    float(np.mean(needed[got])) if got.any() else math.nan
                )
                # A robot that never got there needs more than everything it received: a lower bound.
                per_trial.setdefault(f"signals_to_{suffix}_at_least", []).append(
                    float(np.mean(np.where(got, needed, received)))
                )
                per_trial.setdefault(f"reached_{suffix}", []).append(float(np.mean(got)))
            answers = sum(number(r["signals"]) for r in runs)
            per_trial.setdefault("rohe", []).append(
                sum(number(r["reached_goal"]) for r in runs) / answers if answers else math.nan
            )
        for name, values in per_trial.items():
            mean, se = mean_se(np.array(values))
            row[name], row[f"{name}_se"] = float(mean), float(se)
        for name, metric in (("regret_end", "policy_regret"), ("lo_obstacle_end", "lo_obstacle")):
            row[name], row[f"{name}_se"] = tail_mean(_fleet_series(mine, metric, episodes), TAIL)
        mine_found = [d for d in found if tuple(d[k] for k in KEY) == key]
        row["features"] = _features(mine_found, len(trials))
        rows.append(row)
    for robots in dict.fromkeys(r["robots"] for r in base):
        for name in BASELINES:
            sel = [r for r in base if r["robots"] == robots and r["baseline"] == name]
            if not sel:
                continue
            episodes = 1 + max(int(r["episode"]) for r in sel)
            row = {"robots": int(robots), "competence": name, "discovery": "-"}
            row["trials"] = len({r["trial"] for r in sel})
            for metric_name, metric in (("regret_end", "policy_regret"), ("lo_obstacle_end", "lo_obstacle")):
                row[metric_name], row[f"{metric_name}_se"] = tail_mean(_fleet_series(sel, metric, episodes), TAIL)
            rows.append(row)
    return rows


def _pm(row: dict[str, object], name: str, digits: int = 1, scale: float = 1.0) -> str:
    mean, se = float(str(row.get(name, "nan"))), float(str(row.get(f"{name}_se", "nan")))
    return "-" if math.isnan(mean) else f"{scale * mean:.{digits}f} +- {scale * se:.{digits}f}"


def target(rows: Rows) -> str:
    """The issue's target: 8 robots sharing competence each reach 90% obstacle LO with <= 1/4 of the
    signals of a lone robot (and the same comparison at ``--lo-level``)."""
    out = [
        "## Target",
        "",
        "| fleet | measure | fleet | lone robot | ratio | met (<= 0.25) |",
        "|---|---|---|---|---|---|",
    ]
    by = {(r["robots"], r["competence"], r["discovery"]): r for r in rows}
    for discovery in MODES:
        # A lone robot's competence is its own whichever mode it runs in.
        fleet = by.get((8, "shared", discovery))
        lone = by.get((1, "per-robot", discovery)) or by.get((1, "shared", discovery))
        if fleet is None or lone is None:
            continue
        for suffix in ("90", "lo"):
            name = f"signals_to_{suffix}_per_robot"
            ratio, met = _verdict(fleet, lone, suffix)
            out.append(
                f"| 8 shared, discovery {discovery} | {name} | {_needed(fleet, suffix)} | {_needed(lone, suffix)} "
                f"| {ratio} | {met} |"
            )
    if len(out) == 4:
        out.append("| - | needs robots 1 and 8 with shared competence in the study | - | - | - | - |")
    out += [
        "",
        "A robot that never got there within the run needs more than every signal it received: where some did",
        "not, its side is that lower bound (>=), the ratio a bound, and the target is met or missed only if",
        "the bounds decide it ('open' otherwise).",
    ]
    return "\n".join(out)


def _needed(row: dict[str, object], suffix: str) -> str:
    """The signals a condition's robots needed, as the summary knows them (a lower bound if some never got
    there)."""
    reached = float(str(row[f"reached_{suffix}"]))
    if reached >= 1.0:
        return _pm(row, f"signals_to_{suffix}_per_robot")
    return f">= {_pm(row, f'signals_to_{suffix}_at_least')} (reached {100 * reached:.0f}%)"


def _verdict(fleet: dict[str, object], lone: dict[str, object], suffix: str) -> tuple[str, str]:
    """(ratio, met) of the fleet's signals against the lone robot's at one level, with censoring: a side on
    which every robot got there is known; otherwise only its lower bound is."""

    def bounds(row: dict[str, object]) -> tuple[float, float]:
        low = float(str(row[f"signals_to_{suffix}_at_least"]))
        known = float(str(row[f"reached_{suffix}"])) >= 1.0
        return low, (float(str(row[f"signals_to_{suffix}_per_robot"])) if known else math.inf)

    (fleet_low, fleet_high), (lone_low, lone_high) = bounds(fleet), bounds(lone)
    if math.isfinite(fleet_high) and math.isfinite(lone_high):
        ratio = f"{fleet_high / lone_high:.2f}" if lone_high > 0 else "-"
    elif math.isfinite(fleet_high):
        ratio = f"<= {fleet_high / lone_low:.2f}" if lone_low > 0 else "-"
    elif math.isfinite(lone_high):
        ratio = f">= {fleet_low / lone_high:.2f}" if lone_high > 0 else "-"
    else:
        ratio = "-"
    if fleet_high <= 0.25 * lone_low:
        return ratio, "yes"
    if fleet_low > 0.25 * lone_high:
        return ratio, "NO"
    return ratio, "open"


def summary_markdown(rows: Rows, settings: dict[str, object]) -> str:
    """The table (mean +- standard error over trials) and the target."""
    level = float(str(settings.get("lo_level", 0.6)))
    lines = [
        "# Shared against per-robot competence",
        "",
        f"Campus {settings.get('campus')}, pool {settings.get('pool')}, profile {settings.get('profile')}, "
        f"{settings.get('episodes')} episodes, {settings.get('trials')} trials. Signals to 90% (and to "
        f"{100 * level:.0f}%): signals a robot had received before its first plan at that obstacle "
        "level-optimality, over the robots that got there (reached: their share); end = the last 10 episodes; "
        "rohe = successful deliveries per human answer. Baselines never learn.",
        "",
        "| robots | competence | discovery | trials | signals to 90% | reached 90% (%) "
        f"| signals to {100 * level:.0f}% | regret end | LO obstacle end (%) | rohe "
        "| features (trials @ mean episode) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robots']} | {r['competence']} | {r['discovery']} | {r['trials']} "
            f"| {_pm(r, 'signals_to_90_per_robot')} | {_pm(r, 'reached_90', 0, 100)} "
            f"| {_pm(r, 'signals_to_lo_per_robot')} | {_pm(r, 'regret_end', 3)} "
            f"| {_pm(r, 'lo_obstacle_end', 1, 100)} | {_pm(r, 'rohe', 3)} | {r.get('features', '-')} |"
        )
    return "\n".join([*lines, "", target(rows)]) + "\n"


def _label(row: dict[str, object]) -> str:
    return f"competence {row['competence']}, discovery {row['discovery']}"


def plot_study(out: Path) -> Path:
    """Write summary.json and summary.md and draw signals.png and competence.png from the CSVs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    raw, found, base = (read_csv(out / f) for f in ("raw.csv", "discoveries.csv", "baselines.csv"))
    settings = json.loads((out / "study.json").read_text(encoding="utf-8")) if (out / "study.json").exists() else {}
    rows = summary_rows(raw, found, base, float(settings.get("lo_level", 0.6)))
    write_json(out / "summary.json", rows)
    (out / "summary.md").write_text(summary_markdown(rows, settings), encoding="utf-8")
    learning = [r for r in rows if r["competence"] in MODES]
    labels = list(dict.fromkeys(_label(r) for r in learning))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, name in zip(axes, ("signals_to_lo_per_robot", "signals_to_90_per_robot"), strict=True):
        for label in labels:
            sel = sorted((r for r in learning if _label(r) == label), key=lambda r: int(str(r["robots"])))
            x = [int(str(r["robots"])) for r in sel]
            y = np.array([float(str(r[name])) for r in sel])
            err = np.array([float(str(r[f"{name}_se"])) for r in sel])
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
        ax.set_xscale("log", base=2)
        ax.set_xlabel("robots")
        ax.set_ylabel(name.replace("_", " "))
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "signals.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    sizes = sorted({int(r["robots"]) for r in raw})
    for size in dict.fromkeys((sizes[0], sizes[-1])):
        for key in dict.fromkeys((r["competence"], r["discovery"]) for r in raw):
            mine = [r for r in raw if int(r["robots"]) == size and (r["competence"], r["discovery"]) == key]
            if not mine:
                continue
            episodes = 1 + max(int(r["episode"]) for r in mine)
            signals = nan_mean_rows(_fleet_series(mine, "signals_cumulative", episodes))
            before = np.concatenate([[0.0], signals[:-1]])
            for ax, metric in zip(axes, ("lo_obstacle", "policy_regret"), strict=True):
                ax.plot(
                    before,
                    nan_mean_rows(_fleet_series(mine, metric, episodes)),
                    label=f"{size} robots, {key[0]}/{key[1]}",
                )
    for ax, label in zip(axes, ("obstacle level-optimality", "policy regret"), strict=True):
        ax.set_xlabel("signals received per robot")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "competence.png", dpi=110)
    plt.close(fig)
    return out


def nan_mean_rows(series: np.ndarray) -> np.ndarray:
    """The mean over trials (rows) of a (trials, episodes) series."""
    mean, _ = mean_se(series)
    return np.asarray(mean)


def _check(args: Args) -> None:
    """Raise :class:`ConfigError` for a condition list that cannot run (before any trial does)."""
    from multicas.campus import load_campus

    largest = max(c[0] for c in conditions(args))
    offices = len(load_campus(args.campus).offices)
    if largest > offices:
        raise ConfigError(
            f"--robots: {largest} robots but campus {args.campus!r} has only {offices} offices "
            "(each robot needs its own start office)"
        )


def main(argv: Sequence[str] = ()) -> int:
    """Entry point of ``multicas study shared-vs-per-robot``."""
    args = parse_args(Args, argv, prog="multicas study shared-vs-per-robot", description=__doc__.split("\n\n")[0])
    if args.quick:
        args = replace(args, robots="1,3", trials=1, episodes=6, campus="small")
    out = Path(args.out)
    if not args.plot:
        _check(args)  # bad lists and a campus too small for the fleet fail before anything runs
        run_study(args)
    plot_study(out)
    print((out / "summary.md").read_text(encoding="utf-8"))
    print(f"wrote {out}")
    return 0
