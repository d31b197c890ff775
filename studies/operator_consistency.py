"""Many humans: does modelling who answered (per operator, or latent operator types) help, and does it keep
discovery from mistaking disagreement between operators for a missing state feature?

Set-up: the small campus, ``robots`` robots, shared discovery, ``episodes`` episodes, ``trials`` seeds.
Each condition is a pool of ``size`` operators written as a pool file (``count = N`` populations, noise
ranges: data, not code) in ``<out>/pools/``: a majority population and ``round(share * size)`` dissenters,
noise evenly spaced over ``base +- spread / 2``, under one assignment policy. Two rule families:

* ``active``: the operators disagree only with each other; every rule uses features the robots start
  with (majority: doors in b1, crosswalks when empty; dissenters: doors in b2, crosswalks unless busy),
  so nothing is missing and every feature added is false;
* ``paper``: the majority is the paper's human, the dissenters are cautious (small push doors only,
  crosswalks only when empty): door size and mechanism and crosswalk visibility are missing.

Per condition and seed the CAS runs once per operator model (pooled, per-operator, mixture) on the same
seeds, next to the never-learning baselines (level 0, initial kappa) scored on the same tasks. Measured:
held-out log-loss and accuracy of the three models on the pooled run's records (a seeded 75/25 split,
the robots' initial features, each held-out answer predicted for the operator who gave it), the type
purity of the mixture (truth side: the populations of the pool file), policy regret over the last 10
episodes, feedback signals and false features (those outside ``operators.truth.causal_features``).

Design (``--design``): ``oat`` varies one factor at a time around the base condition (size 4, spread
0.02, share 0.5, round robin, active rules): size {1, 2, 4, 8, 16}, spread {0.02, 0.16}, share {0, 0.25,
0.5}, policy {round_robin, least_busy, fixed}, and the paper rules; ``full`` crosses size x spread x share
x policy.

Command: ``multicas study operator-consistency [--quick] [--trials N] [--episodes N] [--design oat|full]
[--jobs N] [--executor dask://HOST:PORT]``. Outputs (``runs/operator-consistency/``): ``raw.csv`` (one row
per run and model), ``summary.json``, ``summary.md`` (the table and the targets), ``heldout.png``, ``competence.png``;
``--plot`` redraws them from ``raw.csv``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from itertools import product
from pathlib import Path

import numpy as np

from multicas.campus import load_campus
from multicas.errors import ConfigError
from multicas.report import read_csv, write_csv
from operators.pool import load_pool
from operators.truth import causal_features
from studies.common import arg, mean_se, number, parse_args, run_jobs, write_json

MODELS = ("pooled", "per-operator", "mixture")
BASELINES = ("level0", "initial")
CAMPUS = "small"
CONDITION = ("rules", "size", "spread", "share", "policy")
RULES = {
    "active": (
        'door = [{ region = ["b1"] }]\ncrosswalk = [{ traffic = ["empty"] }]',
        'door = [{ region = ["b2"] }]\ncrosswalk = [{ traffic = ["empty", "light"] }]',
    ),
    "paper": (
        'door = [{ mechanism = ["push"], size = ["small"] }, { mechanism = ["push"], size = ["medium"], '
        'region = ["b1"] }]\ncrosswalk = [{ traffic = ["empty"] }, { traffic = ["light"], visibility = ["high"] }]',
        'door = [{ mechanism = ["push"], size = ["small"] }]\ncrosswalk = [{ traffic = ["empty"] }]',
    ),
}
RAW = [*CONDITION, "trial", "operator_model", "heldout_logloss", "heldout_accuracy", "purity", "regret_end"]
RAW += ["lo_obstacle_end", "signals", "false_features", "added"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Args:
    """Arguments of the study (each is a command-line flag)."""

    trials: int = arg(10, "independent seeds per condition")
    episodes: int = arg(20, "episodes per run")
    robots: int = arg(3, "robots per run")
    design: str = arg("oat", "oat (one factor at a time around the base) or full (size x spread x share x policy)")
    noise: float = arg(0.05, "the noise in the middle of every pool's noise range")
    profile: str = arg("counts", "the base feedback profile under every operator model: counts or ga2m")
    jobs: int = arg(2, "worker processes")
    executor: str = arg("", "where trials run: empty = --jobs local processes; dask://HOST:PORT = a Dask cluster")
    out: str = arg("runs/operator-consistency", "output folder")
    quick: bool = arg(False, "a version of under a minute for tests: 3 conditions, 1 trial, 8 episodes")
    plot: bool = arg(False, "only redraw the figures and the summaries from raw.csv in --out")


def conditions(design: str) -> list[dict[str, object]]:
    """The conditions of a design (see the module docstring), without duplicates."""
    base: dict[str, object] = {"rules": "active", "size": 4, "spread": 0.02, "share": 0.5, "policy": "round_robin"}
    out: list[dict[str, object]] = []
    if design == "oat":
        varied: list[tuple[str, Sequence[object]]] = [
            ("size", (1, 2, 4, 8, 16)),
            ("spread", (0.02, 0.16)),
            ("share", (0.0, 0.25, 0.5)),
            ("policy", ("round_robin", "least_busy", "fixed")),
            ("rules", ("active", "paper")),
        ]
        candidates = [{**base, key: v} for key, values in varied for v in values]
    elif design == "full":
        grid = product((1, 2, 4, 8, 16), (0.02, 0.16), (0.0, 0.25, 0.5), ("round_robin", "least_busy", "fixed"))
        candidates = [{**base, "size": n, "spread": s, "share": d, "policy": p} for n, s, d, p in grid]
    else:
        raise ConfigError(f"--design must be oat or full, got {design!r}")
    for c in candidates:
        if int(str(c["size"])) == 1:
            c = {**c, "share": 0.0}
        if c not in out:
            out.append(c)
    return out


def pool_text(condition: dict[str, object], noise: float) -> str:
    """The pool file of a condition: a majority population and a dissenting one (``count = N``)."""
    size, share, spread = int(str(condition["size"])), float(str(condition["share"])), float(str(condition["spread"]))
    dissent = min(size - 1, round(share * size)) if size > 1 else 0
    low, high = max(0.0, noise - spread / 2), min(1.0, noise + spread / 2)
    majority, dissenting = RULES[str(condition["rules"])]
    text = f'[pool]\nassignment = "{condition["policy"]}"\n'
    for name, count, rules in (("agree", size - dissent, majority), ("dissent", dissent, dissenting)):
        if count:
            text += f'\n[[operator]]\nid = "{name}"\ncount = {count}\nnoise = [{low}, {high}]\n'
            text += f"response_steps = 1\n[operator.approve]\n{rules}\n"
    return text


def condition_name(condition: dict[str, object]) -> str:
    """A file-friendly name of a condition."""
    return "_".join(f"{k}{condition[k]}" for k in CONDITION).replace(".", "p")


Job = tuple[dict[str, object], int, str, str, Args]


def heldout(records: list[object], seed: int, profile: str) -> dict[str, dict[str, float]]:
    """Held-out log-loss, accuracy and (mixture) type purity of each operator model on ``records``."""
    from multicas.campus import load_campus as load
    from multicas.discovery import active_features
    from multicas.domain import build_domain
    from multicas.feedback import FeedbackLog, FeedbackRecord
    from multicas.operator_models import OperatorProfile, predict_by_operator
    from multicas.profiles import make_profile_factory

    campus = load(CAMPUS)
    log = FeedbackLog(campus)
    log.extend(r for r in records if isinstance(r, FeedbackRecord))
    domain = build_domain(campus)
    rng = np.random.default_rng(seed)
    losses: dict[str, list[np.ndarray]] = {m: [] for m in MODELS}
    right: dict[str, list[np.ndarray]] = {m: [] for m in MODELS}
    purity = math.nan
    for action in ("open", "cross"):
        table = log.table(action)
        if len(table) < 8:
            continue
        test = rng.random(len(table)) < 0.25
        train = table.subset(np.flatnonzero(~test))
        feats = active_features(domain, "door" if action == "open" else "crosswalk")
        for model in MODELS:
            base = make_profile_factory(profile, seed)()
            fitted = base.fit(train, feats) if model == "pooled" else OperatorProfile(base=base, model=model)
            if isinstance(fitted, OperatorProfile):
                fitted.fit(train, feats)
                if model == "mixture" and action == "open" and fitted.types is not None:
                    labels = fitted.types.labels()
                    groups = [o.split("_")[0] for o in fitted.operators]
                    purity = _purity(labels, groups)
            p = np.clip(predict_by_operator(fitted, table, np.flatnonzero(test)), 1e-6, 1 - 1e-6)
            y = table.yes[test]
            losses[model].append(-(y * np.log(p) + (~y) * np.log1p(-p)))
            right[model].append((p >= 0.5) == y)
    out = {}
    for model in MODELS:
        loss = np.concatenate(losses[model]) if losses[model] else np.zeros(0)
        acc = np.concatenate(right[model]) if right[model] else np.zeros(0)
        out[model] = {
            "heldout_logloss": float(loss.mean()) if loss.size else math.nan,
            "heldout_accuracy": float(acc.mean()) if acc.size else math.nan,
            "purity": purity if model == "mixture" else math.nan,
        }
    return out


def _purity(labels: np.ndarray, groups: Sequence[str]) -> float:
    """Share of operators in the majority true population of their recovered type."""
    total = 0
    for t in np.unique(labels):
        members = [g for g, lab in zip(groups, labels, strict=True) if lab == t]
        total += max(members.count(g) for g in set(members))
    return total / len(groups)


def _one(job: Job) -> list[dict[str, object]]:
    from multicas.runtime import RunConfig, run

    condition, trial, model, pool_path, args = job
    config = RunConfig(
        campus=CAMPUS,
        pool=pool_path,
        robots=args.robots,
        episodes=args.episodes,
        seed=trial,
        profile=args.profile,
        transport="memory",
        operator_model=model,
    )
    result = run(config, progress=False, name=f"oc-{condition_name(condition)}-{model}-{trial}")
    campus = load_campus(CAMPUS)
    causal = causal_features(load_pool(pool_path, campus), campus)
    added = sorted({f"{d['obstacle']}:{f}" for d in result.discoveries for f in str(d["features"]).split("+")})
    false = [a for a in added if a.split(":")[1] not in causal[a.split(":")[0]]]
    tag = {**condition, "trial": trial}

    def tail(rows: list[dict[str, object]], key: str) -> float:
        by_robot: dict[str, list[float]] = {}
        for r in rows:
            by_robot.setdefault(str(r["robot"]), []).append(float(str(r[key])))
        return float(np.mean([np.nanmean(v[-10:]) for v in by_robot.values()]))

    signals = sum(int(str(r["signals"])) for r in result.metrics)
    rows: list[dict[str, object]] = [
        {
            **tag,
            "operator_model": model,
            "regret_end": tail(result.metrics, "policy_regret"),
            "lo_obstacle_end": tail(result.metrics, "level_optimality_obstacle"),
            "signals": signals,
            "false_features": len(false),
            "added": " ".join(added),
        }
    ]
    if model == "pooled":
        scores = heldout(list(result.records), trial, args.profile)
        rows = [{**rows[0], **scores["pooled"]}]
        for other in MODELS[1:]:
            rows.append({**tag, "operator_model": f"heldout:{other}", **scores[other]})
        for baseline in BASELINES:
            mine = [b for b in result.baselines if b["baseline"] == baseline]
            rows.append(
                {
                    **tag,
                    "operator_model": baseline,
                    "regret_end": tail(mine, "policy_regret"),
                    "lo_obstacle_end": tail(mine, "level_optimality_obstacle"),
                }
            )
    return rows


def run_study(args: Args) -> Path:
    """Write the pool files, run every (condition, trial, model) and write ``raw.csv``."""
    out = Path(args.out)
    (out / "pools").mkdir(parents=True, exist_ok=True)
    jobs: list[Job] = []
    for condition in conditions(args.design)[: 3 if args.quick else None]:
        path = out / "pools" / f"{condition_name(condition)}.toml"
        path.write_text(pool_text(condition, args.noise), encoding="utf-8")
        jobs += [(condition, t, m, str(path), args) for t in range(args.trials) for m in MODELS]
    raw = [row for rows in run_jobs(_one, jobs, args.jobs, args.executor) for row in rows]
    write_csv(out / "raw.csv", RAW, _merge_heldout(raw))
    (out / "study.json").write_text(json.dumps(asdict(args), indent=1) + "\n", encoding="utf-8")
    return out


def _merge_heldout(raw: list[dict[str, object]]) -> list[dict[str, object]]:
    """Put each model's held-out scores (measured on the pooled run's records) on that model's own row."""
    key = [*CONDITION, "trial"]
    scores: dict[tuple[object, ...], dict[str, object]] = {
        tuple([*(r[k] for k in key), str(r["operator_model"]).split(":")[1]]): r
        for r in raw
        if str(r["operator_model"]).startswith("heldout:")
    }
    out: list[dict[str, object]] = []
    for r in raw:
        if str(r["operator_model"]).startswith("heldout:"):
            continue
        extra = scores.get(tuple([*(r[k] for k in key), str(r["operator_model"])]), {})
        merged: dict[str, object] = dict(r)
        merged.update({k: extra[k] for k in ("heldout_logloss", "heldout_accuracy", "purity") if k in extra})
        out.append(merged)
    return out


def summary_rows(raw: list[dict[str, str]]) -> list[dict[str, object]]:
    """One row per condition and model: means and standard errors over trials (the rows of summary.json)."""
    rows: list[dict[str, object]] = []
    keys = list(dict.fromkeys(tuple(r[k] for k in CONDITION) for r in raw))
    for cond in keys:
        mine = [r for r in raw if tuple(r[k] for k in CONDITION) == cond]
        for model in (*MODELS, *BASELINES):
            sel = [r for r in mine if r["operator_model"] == model]
            if not sel:
                continue
            row: dict[str, object] = {**dict(zip(CONDITION, cond, strict=True)), "operator_model": model}
            for metric in ("heldout_logloss", "heldout_accuracy", "purity", "regret_end", "lo_obstacle_end"):
                mean, se = mean_se(np.array([number(r[metric]) for r in sel]))
                row[metric], row[f"{metric}_se"] = float(mean), float(se)
            for metric in ("signals", "false_features"):
                mean, se = mean_se(np.array([number(r[metric]) for r in sel]))
                row[metric], row[f"{metric}_se"] = float(mean), float(se)
            row["false_trials"] = sum(number(r["false_features"]) > 0 for r in sel)
            row["trials"] = len(sel)
            rows.append(row)
    return rows


def _pm(mean: object, se: object, digits: int = 3, scale: float = 1.0) -> str:
    m, s = float(str(mean)), float(str(se))
    return "-" if math.isnan(m) else f"{scale * m:.{digits}f} +- {scale * s:.{digits}f}"


def summary_markdown(rows: list[dict[str, object]], args: dict[str, object]) -> str:
    """The table and the targets."""
    lines = [
        "# Many humans: operator models and the consistency of their answers",
        "",
        f"Small campus, {args.get('robots')} robots, {args.get('episodes')} episodes, {args.get('trials')} trials, "
        f"base profile {args.get('profile')}; mean +- standard error over trials. Held-out: log-loss and accuracy "
        "on 25% of the pooled run's answers (each predicted for the operator who gave it); purity: the mixture's "
        "types against the pool's populations; regret and LO obstacle: the last 10 episodes; false features: "
        "features added outside the pool's causal set (per trial, and trials with any).",
        "",
        "| rules | size | spread | share | policy | model | held-out log-loss | held-out accuracy | purity "
        "| regret end (%) | LO obstacle end (%) | signals | false features (trials) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['rules']} | {r['size']} | {r['spread']} | {r['share']} | {r['policy']} | {r['operator_model']} "
            f"| {_pm(r['heldout_logloss'], r['heldout_logloss_se'])} "
            f"| {_pm(r['heldout_accuracy'], r['heldout_accuracy_se'])} | {_pm(r['purity'], r['purity_se'], 2)} "
            f"| {_pm(r['regret_end'], r['regret_end_se'], 1, 100)} "
            f"| {_pm(r['lo_obstacle_end'], r['lo_obstacle_end_se'], 1, 100)} "
            f"| {_pm(r['signals'], r['signals_se'], 0)} "
            f"| {_pm(r['false_features'], r['false_features_se'], 2)} ({r['false_trials']}/{r['trials']}) |"
        )
    return "\n".join([*lines, "", targets(rows)]) + "\n"


def targets(rows: list[dict[str, object]]) -> str:
    """The issue's targets, checked on every condition they apply to."""
    out = ["## Targets", "", "| condition | target | value | met |", "|---|---|---|---|"]
    by: dict[tuple[object, ...], dict[str, dict[str, object]]] = {}
    for r in rows:
        by.setdefault(tuple(r[k] for k in CONDITION), {})[str(r["operator_model"])] = r
    for cond, models in by.items():
        name = "/".join(str(c) for c in cond)
        pooled, per, mix = (float(str(models[m]["heldout_logloss"])) for m in MODELS)
        size, share = int(str(cond[1])), float(str(cond[3]))
        if share > 0:
            best = min(per, mix)
            out.append(
                f"| {name} | per-operator or mixture log-loss <= 0.8 x pooled | {best / pooled:.3f} "
                f"| {'yes' if best <= 0.8 * pooled else 'NO'} |"
            )
            purity = float(str(models["mixture"]["purity"]))
            out.append(f"| {name} | mixture purity >= 0.9 | {purity:.2f} | {'yes' if purity >= 0.9 else 'NO'} |")
        elif size > 1:
            out.append(
                f"| {name} | identical operators: mixture within 2% of pooled | {mix / pooled:.3f} "
                f"| {'yes' if mix <= 1.02 * pooled else 'NO'} |"
            )
        if cond[0] == "active":
            for m in MODELS[1:]:
                f = models[m]
                ok = f["false_trials"] == 0
                out.append(
                    f"| {name} | {m}: no false feature in any trial | {f['false_trials']}/{f['trials']} "
                    f"| {'yes' if ok else 'NO'} |"
                )
    return "\n".join(out)


def plot_study(out: Path) -> Path:
    """Draw heldout.png and competence.png and write summary.json and summary.md from raw.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    raw = read_csv(out / "raw.csv")
    settings = json.loads((out / "study.json").read_text(encoding="utf-8")) if (out / "study.json").exists() else {}
    rows = summary_rows(raw)
    write_json(out / "summary.json", [{"condition": condition_name(r), **r} for r in rows])
    (out / "summary.md").write_text(summary_markdown(rows, settings), encoding="utf-8")
    labels = list(dict.fromkeys(condition_name(r) for r in rows))
    x = np.arange(len(labels))
    panels = (
        ("heldout.png", (("heldout_logloss", "held-out log-loss", 1.0), ("heldout_accuracy", "accuracy", 1.0)), MODELS),
        (
            "competence.png",
            (("regret_end", "policy regret end (%)", 100.0), ("false_features", "false features per trial", 1.0)),
            (*MODELS, *BASELINES),
        ),
    )
    for file, metrics, models in panels:
        fig, axes = plt.subplots(len(metrics), 1, figsize=(max(8, 0.7 * len(labels)), 7), sharex=True)
        for ax, (metric, label, scale) in zip(axes, metrics, strict=True):
            for i, model in enumerate(models):
                sel = {condition_name(r): r for r in rows if r["operator_model"] == model}
                mean = np.array([float(str(sel[c][metric])) if c in sel else math.nan for c in labels])
                se = np.array([float(str(sel[c][f"{metric}_se"])) if c in sel else math.nan for c in labels])
                if np.isnan(mean).all():
                    continue
                offset = (i - (len(models) - 1) / 2) * 0.8 / len(models)
                ax.bar(x + offset, scale * mean, 0.8 / len(models), yerr=scale * se, label=model, capsize=2)
            ax.set_ylabel(label)
        axes[0].legend(fontsize=7, ncol=len(models))
        axes[-1].set_xticks(x, labels, rotation=60, ha="right", fontsize=6)
        fig.tight_layout()
        fig.savefig(out / file, dpi=110)
        plt.close(fig)
    return out


def main(argv: Sequence[str] = ()) -> int:
    """Entry point of ``multicas study operator-consistency``."""
    args = parse_args(Args, argv, prog="multicas study operator-consistency", description=__doc__.split("\n\n")[0])
    if args.quick:
        args = replace(args, trials=1, episodes=8, robots=2)
    out = Path(args.out)
    if not args.plot:
        run_study(args)
    plot_study(out)
    print((out / "summary.md").read_text(encoding="utf-8"))
    print(f"wrote {out}")
    return 0
