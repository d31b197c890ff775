"""What learning costs: the default `multicas run` with GA2M profiles vs counts, and a 16-robot fleet.

Three measurements (``--parts``, comma separated; all by default):

- ``ratio``: the default ``multicas run`` (large campus, 4 robots, default pool, shared discovery, Zenoh on
  loopback, 60 episodes) with ``--profile ga2m`` and with ``--profile counts``, in this process, interleaved
  ``--repeats`` times; the minimum of each is compared (target: GA2M <= 1.3 x counts), and the median of
  the ratios of each GA2M run to the counts run after it is printed too (less moved by one lucky run).
  interpret is imported before the clock starts (its one-off import, about a second, is not part of either
  run);
- ``heldout``: the GA2M settings against earlier ones (early stopping after 20 rounds; the settings before
  the learning-cost work; the level as an EBM input) on the records of the GA2M run: each robot's
  records of each obstacle action in arrival order, a profile refitted after every episode on the robot's
  records so far (as a robot does) and scored on the next episode's answers (prequential log-loss, the
  answers it had not seen), over the campus's initial features and over every feature of the kind; the
  counts profile is shown for reference; and the fleet's stream (every robot's records as one, as the
  default run's shared profile learns them) with and without the one-off hyperparameter search
  (``--ga2m-search``);
- ``fleet``: the large campus with 16 robots and 150 episodes, every other setting the default (target
  <= 45 s on 2 cores).

Usage: python benchmarks/learning.py [--parts ratio,heldout,fleet] [--repeats 1] [--fleet-episodes 150]
The last printed line is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from multicas.campus import Campus, load_campus
from multicas.domain import kind_features
from multicas.feedback import KIND_OF_ACTION, CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord
from multicas.ga2m import GA2MProfile, GA2MSettings
from multicas.runtime import RunConfig, run


def previous_settings() -> GA2MSettings:
    """The GA2M fit settings before the learning-cost work (EBM's 75 smoothing rounds, 300 rounds at 0.05)."""
    return GA2MSettings(learning_rate=0.05, max_rounds=300, smoothing_rounds=75)


#: CPU seconds (every thread of this process) of each timed run, in order: less sensitive than the wall
#: time to the load other processes put on a shared machine.
CPU_SECONDS: list[float] = []


def slower_stopping_settings() -> GA2MSettings:
    """The GA2M fit settings before early stopping after 5 rounds without a gain (20 rounds)."""
    return GA2MSettings(early_stopping_rounds=20)


def timed_run(config: RunConfig) -> tuple[float, list[FeedbackRecord]]:
    """Wall seconds of one run, and its records (its CPU seconds are appended to :data:`CPU_SECONDS`)."""
    started, cpu = time.perf_counter(), time.process_time()
    result = run(config, progress=False)
    CPU_SECONDS.append(time.process_time() - cpu)
    return time.perf_counter() - started, result.records


def prequential(
    records: Sequence[FeedbackRecord],
    campus: Campus,
    make: Callable[[], FeedbackProfile],
    features: str,
    *,
    fleet: bool = False,
) -> tuple[float, int, float]:
    """Mean log-loss on each next episode's answers, the rows scored and the seconds spent fitting.

    ``features`` is ``initial`` (the campus's starting features of the kind) or ``all`` (every feature);
    ``fleet``: one profile learns every robot's records (the shared competence) instead of one per robot.
    """
    if fleet:
        records = [dataclasses.replace(r, robot="fleet") for r in records]
    total, rows, fit_s = 0.0, 0, 0.0
    robots = sorted({r.robot for r in records})
    for robot in robots:
        mine = sorted((r for r in records if r.robot == robot), key=lambda r: (r.episode, r.step))
        for action, kind in KIND_OF_ACTION.items():
            own = [r for r in mine if r.action == action]
            feats = kind_features(campus.active, kind) if features == "initial" else campus.kind_features(kind)
            profile, log = make(), FeedbackLog(campus)
            for episode in sorted({r.episode for r in own}):
                new = [r for r in own if r.episode == episode]
                if len(log):
                    table = log.table(action)
                    started = time.perf_counter()
                    profile.fit(table, feats)
                    fit_s += time.perf_counter() - started
                    probe = FeedbackLog(campus)
                    probe.extend(new)
                    test = probe.table(action)
                    p = profile.predict_yes(test.codes[:, test.column_indices(feats)], test.level)
                    p = np.clip(p, 1e-3, 1 - 1e-3)
                    total -= float(np.sum(np.where(test.yes, np.log(p), np.log1p(-p))))
                    rows += len(test)
                log.extend(new)
    return (total / rows if rows else math.nan), rows, fit_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parts", default="ratio,heldout,fleet")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--fleet-episodes", type=int, default=150)
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    import interpret.glassbox  # noqa: F401  (the one-off import is not part of either run)

    out: dict[str, object] = {}
    records: list[FeedbackRecord] = []
    if "ratio" in parts or "heldout" in parts:
        times: dict[str, list[float]] = {"ga2m": [], "counts": []}
        cpu: dict[str, list[float]] = {"ga2m": [], "counts": []}
        for _ in range(args.repeats if "ratio" in parts else 1):
            for profile in times if "ratio" in parts else ("ga2m",):
                wall, got = timed_run(RunConfig(profile=profile))
                times[profile].append(wall)
                cpu[profile].append(CPU_SECONDS[-1])
                records = got if profile == "ga2m" else records
        if "ratio" in parts:
            best = {k: min(v) for k, v in times.items()}
            best_cpu = {k: min(v) for k, v in cpu.items()}
            ratio, cpu_ratio = best["ga2m"] / best["counts"], best_cpu["ga2m"] / best_cpu["counts"]
            # each GA2M run against the counts run right after it: a lucky (or unlucky) run moves the minimum
            # of one side only, the median of these pairs much less
            paired = float(np.median([g / c for g, c in zip(times["ga2m"], times["counts"], strict=True)]))
            print(
                f"default run: ga2m {best['ga2m']:.1f} s, counts {best['counts']:.1f} s, "
                f"ratio {ratio:.2f} (target <= 1.3), median of the {len(times['ga2m'])} paired ratios "
                f"{paired:.2f}; CPU {best_cpu['ga2m']:.1f} s vs {best_cpu['counts']:.1f} s, ratio {cpu_ratio:.2f}"
            )
            out.update(ga2m_s=round(best["ga2m"], 2), counts_s=round(best["counts"], 2), ratio=round(ratio, 3))
            out["paired_ratio"] = round(paired, 3)
            out.update(cpu_ratio=round(cpu_ratio, 3))
            out["runs"] = {k: [round(x, 2) for x in v] for k, v in times.items()}
            out["cpu"] = {k: [round(x, 2) for x in v] for k, v in cpu.items()}
    if "heldout" in parts:
        campus = load_campus(RunConfig().campus)
        makers: dict[str, Callable[[], FeedbackProfile]] = {
            "ga2m": lambda: GA2MProfile(seed=0),
            "ga2m_stop20": lambda: GA2MProfile(settings=slower_stopping_settings(), seed=0),
            "ga2m_previous": lambda: GA2MProfile(settings=previous_settings(), seed=0),
            "ga2m_level_term": lambda: GA2MProfile(settings=GA2MSettings(level_term=True), seed=0),
            "counts": CountsProfile,
        }
        heldout: dict[str, dict[str, float]] = {}
        for features in ("initial", "all"):
            for name, make in makers.items():
                loss, rows, fit_s = prequential(records, campus, make, features)
                heldout[f"{name}/{features}"] = {"logloss": round(loss, 4), "rows": rows, "fit_s": round(fit_s, 2)}
                print(
                    f"held-out ({features} features) {name:15s} log-loss {loss:.4f} on {rows} answers, "
                    f"fits {fit_s:.1f} s"
                )
        fleet_makers: dict[str, Callable[[], FeedbackProfile]] = {
            "ga2m": lambda: GA2MProfile(seed=0),
            "ga2m_search": lambda: GA2MProfile(settings=GA2MSettings(search=True), seed=0),
            "counts": CountsProfile,
        }
        for features in ("initial", "all"):
            for name, make in fleet_makers.items():
                loss, rows, fit_s = prequential(records, campus, make, features, fleet=True)
                row = {"logloss": round(loss, 4), "rows": rows, "fit_s": round(fit_s, 2)}
                heldout[f"fleet/{name}/{features}"] = row
                print(
                    f"held-out fleet ({features} features) {name:11s} log-loss {loss:.4f} on {rows} answers, "
                    f"fits {fit_s:.1f} s"
                )
        out["heldout"] = heldout
    if "fleet" in parts:
        wall, _ = timed_run(RunConfig(robots=16, episodes=args.fleet_episodes))
        print(
            f"16 robots x {args.fleet_episodes} episodes, large campus: {wall:.1f} s (target <= 45 s for 150), "
            f"CPU {CPU_SECONDS[-1]:.1f} s"
        )
        out["fleet_s"] = round(wall, 2)
        out["fleet_cpu_s"] = round(CPU_SECONDS[-1], 2)
        out["fleet_episodes"] = args.fleet_episodes
    print(json.dumps(out))


if __name__ == "__main__":
    main()
