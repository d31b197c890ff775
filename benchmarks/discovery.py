"""Benchmark: discrimination scoring and one full feature-discovery pass on 10,000 door feedback rows.

Set-up: the reference campus, the paper's operator (operators/data/paper.toml), feedback at closed
doors drawn uniformly over door states, levels 1 and 2, every global value uniform; the robot's active
features are the campus's initial ones (door: region + state). Measured (median of a few runs):

- scoring: :func:`multicas.discovery.discrimination_scores` over ALL rows and every candidate
  (singles and pairs), the worst case (a pass scores the sampled state's context rows only);
- pass: one :func:`multicas.discovery.discover` call with the current GA2M profiles given (as the run
  loop has them): state sampling, split, scoring, k + 1 GA2M fits, validation and the check.

Usage: ``python benchmarks/discovery.py [--rows 10000] [--repeats 5] [--seed 0]``.
The last printed line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from multicas.campus import GLOBAL, load_campus
from multicas.discovery import (
    DiscoveryResult,
    DiscoverySettings,
    active_features,
    candidate_sets,
    discover,
    discrimination_scores,
)
from multicas.domain import build_domain
from multicas.feedback import FeedbackLog, FeedbackRecord
from multicas.ga2m import GA2MProfile
from multicas.types import OBSTACLE_ACTION
from operators.pool import load_pool


def build_log(rows: int, seed: int) -> tuple[FeedbackLog, object]:
    """``rows`` door feedback records from the paper's operator, and the initial domain."""
    campus = load_campus("reference")
    domain = build_domain(campus)
    operator = load_pool("paper", campus).operators[0]
    rng = np.random.default_rng(seed)
    doors = [ob for ob in campus.obstacles.values() if ob.kind == "door"]
    action = OBSTACLE_ACTION["door"]
    log = FeedbackLog(campus)
    records = []
    for step in range(rows):
        door = doors[int(rng.integers(len(doors)))]
        features = {**door.features, "state": "closed"}
        for name, values in campus.features[GLOBAL].items():
            features[name] = values[int(rng.integers(len(values)))]
        level = int(rng.integers(1, 3))
        signal = operator.answer(action, level, features, rng)
        records.append(
            FeedbackRecord(
                record_id=FeedbackRecord.new_id("bench", "r0", 0, step),
                robot="r0",
                operator=operator.id,
                episode=step // 100,
                step=step,
                action=action,
                level=level,
                signal=signal.value,
                features=features,
            )
        )
    log.extend(records)
    return log, domain


def main() -> None:
    """Run the benchmark and print a table, then one JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    t0 = time.perf_counter()
    log, domain = build_log(args.rows, args.seed)
    action = OBSTACLE_ACTION["door"]
    table = log.table(action)
    build_s = time.perf_counter() - t0
    cands = candidate_sets(domain, "door", pairs=True)

    score_times = []
    for _ in range(max(args.repeats, 3) * 4):
        t = time.perf_counter()
        discrimination_scores(table, slice(None), cands)
        score_times.append(time.perf_counter() - t)
    scoring_ms = 1000 * statistics.median(score_times)

    def factory() -> GA2MProfile:
        return GA2MProfile(seed=args.seed)

    factory().fit(table.subset(np.arange(100)), active_features(domain, "door"))  # import interpret, warm up
    t = time.perf_counter()
    current = {action: factory().fit(table, active_features(domain, "door"))}
    current_fit_ms = 1000 * (time.perf_counter() - t)

    def passes(settings: DiscoverySettings) -> tuple[float, DiscoveryResult]:
        times, result = [], None
        for r in range(args.repeats):
            t = time.perf_counter()
            result = discover(
                {action: table}, domain, factory, np.random.default_rng([args.seed, r]), settings, profiles=current
            )
            times.append(time.perf_counter() - t)
        if result is None:
            raise SystemExit("--repeats must be >= 1")
        return 1000 * statistics.median(times), result

    settings = DiscoverySettings()
    pass_ms, result = passes(settings)
    pass3_ms, result3 = passes(DiscoverySettings(k=3))
    rows_per_s = args.rows / (pass_ms / 1000)

    print(
        f"discovery benchmark: reference campus, paper operator, {args.rows} door rows "
        f"(built in {build_s:.2f} s), {len(cands)} candidates, k={settings.k}"
    )
    print(f"{'measure':<42}{'median':>12}{'target':>10}")
    print(f"{'scoring, all rows x all candidates':<42}{scoring_ms:>10.2f}ms{'<= 50ms':>10}")
    print(f"{'current GA2M fit (region+state, all rows)':<42}{current_fit_ms:>10.1f}ms{'':>10}")
    print(f"{'one discovery pass':<42}{pass_ms:>10.1f}ms{'<= 3000ms':>10}")
    print(f"{'one discovery pass, k=3 (journal)':<42}{pass3_ms:>10.1f}ms{'':>10}")
    print(f"{'rows per second (pass, k=1)':<42}{rows_per_s:>12.0f}")
    for name, res in (("k=1", result), ("k=3", result3)):
        print(f"{name}: accepted={res.accepted} features={res.features} reason={res.reason!r}")
        print(f"     evaluated (validation accuracy): {[(d, round(a, 3)) for d, a in res.evaluated]}")
    print(f"top candidates: {[(d, round(s, 3)) for d, s in result.candidates[:5]]}")
    print(
        json.dumps(
            {
                "scoring_ms": round(scoring_ms, 3),
                "discovery_pass_ms": round(pass_ms, 1),
                "rows": args.rows,
                "rows_per_s": round(rows_per_s),
                "accepted_features": list(result.features),
                "discovery_pass_k3_ms": round(pass3_ms, 1),
                "accepted_features_k3": list(result3.features),
            }
        )
    )


if __name__ == "__main__":
    main()
