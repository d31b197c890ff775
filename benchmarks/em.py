"""Benchmark: learning operator types by EM (choice of K by held-out likelihood included) on 50,000 records.

Set-up: 16 operators of two types (8 each) with per-operator noise from 0.02 to 0.10, answering in 200
cells (contexts x levels) drawn uniformly; type A approves a random 60% of the cells, type B agrees with
A on half of the cells and answers the opposite elsewhere. Measured (median of a few runs):

- aggregate: the records into (operators x cells) counts (one ``bincount``);
- select: :func:`multicas.mixture.select_types`: K = 1..4 on 3 folds (3 EM starts each), then the chosen K
  on every record; the purity of the recovered types is printed as a check.

Usage: ``python benchmarks/em.py [--records 50000] [--repeats 5] [--seed 0]``.
The last printed line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from multicas.mixture import MixtureSettings, cell_counts, select_types


def synthetic(records: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(operator, cell, yes, true type) per record (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n_ops, n_cells = 16, 200
    rule_a = rng.random(n_cells) < 0.6
    rule_b = np.where(rng.random(n_cells) < 0.5, rule_a, ~rule_a)
    truth = np.repeat([0, 1], n_ops // 2)
    noise = np.linspace(0.02, 0.10, n_ops)
    operator = rng.integers(n_ops, size=records)
    cell = rng.integers(n_cells, size=records)
    rule = np.where(truth[operator] == 0, rule_a[cell], rule_b[cell])
    flip = rng.random(records) < noise[operator]
    yes = np.where(flip, rng.random(records) < 0.5, rule)
    return operator, cell, yes, truth


def purity(labels: np.ndarray, truth: np.ndarray) -> float:
    """Share of operators in the majority true type of their recovered type."""
    total = 0
    for t in np.unique(labels):
        members = truth[labels == t]
        total += int(np.bincount(members).max())
    return total / len(truth)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    operator, cell, yes, truth = synthetic(args.records, args.seed)
    settings = MixtureSettings()
    aggregate, select = [], []
    mix = None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        cell_counts(operator, cell, yes, 16, 200)
        t1 = time.perf_counter()
        mix = select_types(operator, cell, yes, 16, 200, settings)
        t2 = time.perf_counter()
        aggregate.append(1e3 * (t1 - t0))
        select.append(t2 - t1)
    assert mix is not None
    select_s = statistics.median(select)
    aggregate_ms = statistics.median(aggregate)
    pure = purity(mix.labels(), truth)
    per_s = args.records / select_s
    print(f"EM benchmark: {args.records} records, 16 operators of 2 types, 200 cells, K = 1..{settings.max_types}")
    print(f"{'measure':<46}{'median':>12}{'target':>10}")
    print(f"{'aggregate records into counts':<46}{aggregate_ms:>10.2f}ms{'':>10}")
    print(f"{'select K (3 folds) and fit on every record':<46}{select_s:>11.3f}s{'<= 1s':>10}")
    print(f"{'records per second':<46}{per_s:>12.0f}")
    print(f"chosen K = {mix.k}, held-out log-likelihood per K = {[round(s, 1) for s in mix.heldout]}")
    print(f"type purity = {pure:.3f}")
    print(
        json.dumps(
            {
                "records": args.records,
                "em_s": round(select_s, 4),
                "records_per_s": round(per_s),
                "aggregate_ms": round(aggregate_ms, 3),
                "types": mix.k,
                "purity": round(pure, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
