"""End-to-end cost of Zenoh: the default `multicas run` over real loopback sessions vs in memory.

Target (issue 5): the Zenoh run costs <= 20% more wall time than the same run over the in-memory
transport, and gives identical metrics. Each transport runs ``--repeats`` times, interleaved; the
minimum of each is compared (the least disturbed run on a shared 2-core machine).

Usage: python benchmarks/run_overhead.py [--repeats 2] [--episodes 60]
The last printed line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

from multicas.runtime import RunConfig, run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=RunConfig().episodes)
    args = parser.parse_args()
    times: dict[str, list[float]] = {"memory": [], "zenoh": []}
    metrics: dict[str, str] = {}
    for _ in range(args.repeats):
        for transport in ("memory", "zenoh"):
            started = time.perf_counter()
            result = run(RunConfig(transport=transport, episodes=args.episodes), progress=False)
            times[transport].append(time.perf_counter() - started)
            metrics[transport] = json.dumps(result.metrics)
    best = {k: min(v) for k, v in times.items()}
    overhead = best["zenoh"] / best["memory"] - 1.0
    print(
        f"default run ({args.episodes} episodes): memory {best['memory']:.2f} s, zenoh {best['zenoh']:.2f} s, "
        f"overhead {100 * overhead:.1f}% (target <= 20%)"
    )
    print(
        json.dumps(
            {
                "memory_s": round(best["memory"], 3),
                "zenoh_s": round(best["zenoh"], 3),
                "overhead_pct": round(100 * overhead, 1),
                "identical_metrics": metrics["memory"] == metrics["zenoh"],
                "meets_target": overhead <= 0.20,
                "runs": {k: [round(x, 3) for x in v] for k, v in times.items()},
            }
        )
    )


if __name__ == "__main__":
    main()
