"""Benchmark: feedback round trip and feedback-record throughput over in-process Zenoh on loopback.

Set-up: two peer sessions in this process (one listens on a free 127.0.0.1 port, the other connects;
scouting off), the default pool of three operators on the reference campus.

- Round trip: the :class:`operators.service.OperatorService` serves in session A; a
  :class:`operators.authority.PoolAuthority` with a :class:`multicas.transport.ZenohBackend` asks
  from session B. Each request is one robot's query at its own env step (so an operator is free
  again, nobody is "busy"), levels 1 and 2 alternating, door and crosswalk situations alternating.
  Timed: ``authority.request`` (assignment + JSON encode + get + operator answer + decode), after a
  warm-up. Targets: p50 <= 1 ms, p99 <= 5 ms.
- Throughput: a :class:`multicas.discovery.service.DiscoveryService` with a SQLite store (WAL) in
  session A, one :class:`multicas.transport.RecordPublisher` per robot in session B. Timed: from the
  first publish until the store holds every record (counted in SQLite). Target: >= 20,000 records/s,
  none lost.

Usage: ``python benchmarks/transport.py [--requests 3000] [--warmup 300] [--records 50000] [--robots 4]``.
The last printed line is one JSON object with rtt_p50_ms, rtt_p99_ms, records_per_s, records_sent,
records_stored (and a few more details).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from multicas.campus import load_campus
from multicas.discovery.service import DiscoveryService
from multicas.feedback import FeedbackRecord
from multicas.messages import FeedbackQuery
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, ZenohBackend, peer_pair
from operators.authority import PoolAuthority
from operators.pool import load_pool
from operators.service import OperatorService

DOOR = {"region": "b1", "mechanism": "push", "size": "small", "state": "closed", "time_of_day": "morning"}
CROSSWALK = {"region": "r1", "visibility": "high", "traffic": "light", "time_of_day": "afternoon"}


def round_trip(a: zenoh.Session, b: zenoh.Session, *, requests: int, warmup: int) -> dict[str, float]:
    """Time PoolAuthority.request over Zenoh; returns percentiles in milliseconds."""
    pool = load_pool("default", load_campus("reference"))
    run = "bench_rtt"
    with OperatorService(a, pool, run=run, seed=0) as service, ZenohBackend(b, run, timeout_s=2.0) as backend:
        if not backend.wait_alive(pool.ids, 10.0):
            raise SystemExit("operators did not come up")
        authority = PoolAuthority(pool, seed=0, backend=backend)
        times = np.empty(requests)
        statuses: dict[str, int] = {}
        for i in range(warmup + requests):
            door = i % 2 == 0
            query = FeedbackQuery(
                run=run,
                robot=f"robot_{i % 4}",
                robot_index=i % 4,
                episode=0,
                step=10 * i,
                action="open" if door else "cross",
                level=1 + (i // 2) % 2,
                features=DOOR if door else CROSSWALK,
            )
            start = time.perf_counter()
            answer = authority.request(query)
            elapsed = time.perf_counter() - start
            statuses[answer.status] = statuses.get(answer.status, 0) + 1
            if i >= warmup:
                times[i - warmup] = elapsed
        if statuses.get("ok", 0) != warmup + requests:
            raise SystemExit(f"not every request was answered: {statuses}")
        served = service.good
    ms = times * 1e3
    return {
        "rtt_p50_ms": float(np.percentile(ms, 50)),
        "rtt_p90_ms": float(np.percentile(ms, 90)),
        "rtt_p99_ms": float(np.percentile(ms, 99)),
        "rtt_max_ms": float(ms.max()),
        "rtt_requests": requests,
        "rtt_served": served,
    }


def throughput(a: zenoh.Session, b: zenoh.Session, *, records: int, robots: int, folder: Path) -> dict[str, float]:
    """Publish ``records`` feedback records from ``robots`` robots; time until all are in SQLite."""
    run = "bench_thr"
    data = [
        FeedbackRecord(
            record_id=FeedbackRecord.new_id(run, f"robot_{i % robots}", i // 1000, i),
            robot=f"robot_{i % robots}",
            operator=("op_paper", "op_cautious", "op_daytime")[i % 3],
            episode=i // 1000,
            step=i % 1000,
            action="open" if i % 2 else "cross",
            level=1 + (i // 2) % 2,
            signal=("approve", "none")[(i // 2) % 2],
            features=DOOR if i % 2 else CROSSWALK,
            run=run,
        )
        for i in range(records)
    ]
    with (
        FeedbackStore(folder / "feedback.sqlite") as store,
        DiscoveryService(a, store, run=run, on_step=None) as service,
    ):
        publishers = {f"robot_{k}": RecordPublisher(b, run, f"robot_{k}") for k in range(robots)}
        for publisher in publishers.values():
            if not publisher.wait_matched(10.0):
                raise SystemExit("the discovery service's subscriber did not match")
        start = time.perf_counter()
        for record in data:
            publishers[record.robot].publish(record)
        published_s = time.perf_counter() - start
        service.wait_stored(records, timeout_s=120.0)
        elapsed = time.perf_counter() - start
        stored = store.count()
        for publisher in publishers.values():
            publisher.close()
        stats = service.stats()
    return {
        "records_per_s": records / elapsed,
        "records_sent": sum(p.published for p in publishers.values()),
        "records_stored": stored,
        "records_publish_s": published_s,
        "records_total_s": elapsed,
        "records_duplicates": stats["duplicates"],
        "records_bad": stats["bad_records"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=3000)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--records", type=int, default=50_000)
    parser.add_argument("--robots", type=int, default=4)
    args = parser.parse_args()
    zenoh.init_log_from_env_or("error")
    result: dict[str, object] = {"python": platform.python_version()}
    with peer_pair() as (a, b), tempfile.TemporaryDirectory() as folder:
        result.update(round_trip(a, b, requests=args.requests, warmup=args.warmup))
        print(
            f"round trip: p50 {result['rtt_p50_ms']:.3f} ms, p90 {result['rtt_p90_ms']:.3f} ms, "
            f"p99 {result['rtt_p99_ms']:.3f} ms, max {result['rtt_max_ms']:.3f} ms over {args.requests}"
        )
        result.update(throughput(a, b, records=args.records, robots=args.robots, folder=Path(folder)))
        print(
            f"records: {result['records_per_s']:.0f}/s, {result['records_stored']} of {result['records_sent']} "
            f"stored in {result['records_total_s']:.2f} s"
        )
    result["targets_met"] = bool(
        result["rtt_p50_ms"] <= 1.0
        and result["rtt_p99_ms"] <= 5.0  # type: ignore[operator]
        and result["records_per_s"] >= 20_000
        and result["records_stored"] == result["records_sent"]  # type: ignore[operator]
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
