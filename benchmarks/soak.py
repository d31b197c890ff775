"""Soak: 16 robots and 4 operators over a Zenoh router for minutes, with faults; nothing may be lost or leak.

Every piece is a process of its own on 127.0.0.1 (scouting off): a router, four ``multicas operators``
(one operator each, round-robin assignment) and ``multicas discovery --store-only`` (it stores and
acknowledges records and answers steps; Algorithm 1 itself keeps every record in memory by design, so it
is left out of a memory soak). This process plays 16 robots: every step each robot asks the pool
(:class:`~operators.authority.PoolAuthority` over a :class:`~multicas.transport.ZenohBackend`) about a
door or a crosswalk, publishes a feedback record for every answer (a
:class:`~multicas.transport.RecordPublisher` per robot), and every 50 steps ends an "episode": it waits
until the store acknowledged every record and asks for a discovery step.

Faults (on unless ``--no-faults``): at 20% of the time one operator is killed with SIGKILL (the others
take its requests), at 35% the discovery service is killed (records published meanwhile wait in the
robots' outboxes) and at 38% restarted on the same store, at 55% the router is killed and restarted,
at 70% the killed operator comes back.

Checks: records produced = records stored (distinct ids in SQLite), no process died unexpectedly, and the
peak memory (resident set of all processes together) over the whole soak is within 10% of the peak over
its first minute (over its first half for soaks of two minutes or less). The last line is one JSON object.

Usage: ``python benchmarks/soak.py [MINUTES]`` (default 1; ``10`` for the long soak; ``--no-faults``).
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import zenoh

from multicas.campus import load_campus
from multicas.discovery.client import DiscoveryClient
from multicas.errors import MulticasError
from multicas.feedback import FeedbackRecord
from multicas.messages import FeedbackQuery
from multicas.transport import RecordPublisher, ZenohBackend, free_port, loopback_endpoint, open_session
from multicas.transport.config import TransportConfig
from multicas.transport.process import ServiceProcess
from multicas.transport.security import generate_credentials, identities
from operators.authority import PoolAuthority
from operators.pool import load_pool

RUN = "soak"
ROBOTS = 16
CAMPUS = "small"
STEPS_PER_EPISODE = 50
#: The four operators of the benchmark (a pool file next to this script).
POOL = (Path(__file__).parent / "four_operators.toml").read_text(encoding="utf-8")
DOORS = [
    {"region": r, "size": s, "color": "red", "mechanism": m, "state": "closed", "time_of_day": "morning"}
    for r in ("b1", "b2")
    for s in ("small", "medium", "large")
    for m in ("push", "pull")
]
CROSSWALKS = [
    {"region": "r1", "visibility": v, "street": "one_way", "traffic": t, "time_of_day": "midday"}
    for v in ("low", "high")
    for t in ("empty", "light", "busy")
]


def rss_kb(pid: int | str) -> int:
    """Resident set size of a process in kB (0 if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return 0
    return 0


class Pieces:
    """The service processes of the soak, restartable by name."""

    def __init__(self, folder: Path) -> None:
        self.router_ep = loopback_endpoint(free_port())
        (folder / "pool.toml").write_text(POOL, encoding="utf-8")
        self.credentials = generate_credentials(folder / "credentials", identities(16))
        secure = ["--credentials", str(self.credentials.path)]
        base = ["--run", RUN, "--campus", CAMPUS, "--connect", self.router_ep, *secure]
        router = ["-m", "multicas.transport.router", "--listen", self.router_ep, "--run", RUN, *secure]
        self.args: dict[str, list[str]] = {"router": router}
        for k in range(4):
            self.args[f"op_{k}"] = ["-m", "operators.service", "--pool", str(folder / "pool.toml"), *base]
            self.args[f"op_{k}"] += ["--operator", f"op_{k}", "--seed", "0"]
        self.args["discovery"] = ["-m", "multicas.discovery.cli", "--store", str(folder / "feedback.sqlite")]
        self.args["discovery"] += [*base, "--store-only"]
        self.procs: dict[str, ServiceProcess] = {}
        self.unexpected_exits = 0
        self._lock = threading.Lock()
        for name in self.args:
            self.start(name)

    def start(self, name: str) -> None:
        proc = ServiceProcess(self.args[name], ready_timeout_s=60.0)
        with self._lock:
            self.procs[name] = proc

    def kill(self, name: str) -> None:
        with self._lock:
            proc = self.procs.pop(name)
        proc.kill()

    def check(self) -> None:
        with self._lock:
            for name, proc in list(self.procs.items()):
                if proc.returncode is not None:
                    self.unexpected_exits += 1
                    print(f"{name} exited with {proc.returncode}: {' | '.join(proc.lines[-3:])}")
                    del self.procs[name]

    def memory_kb(self) -> int:
        with self._lock:
            pids = [p.pid for p in self.procs.values()]
        return sum(rss_kb(pid) for pid in pids) + rss_kb("self")

    def stop(self) -> dict[str, int]:
        with self._lock:
            return {name: proc.stop() for name, proc in self.procs.items()}


class Watcher(threading.Thread):
    """Samples memory every second and carries out the fault schedule, beside the robots' loop."""

    def __init__(self, pieces: Pieces, seconds: float, schedule: list[tuple[float, str]]) -> None:
        super().__init__(name="soak-watcher", daemon=True)
        self.pieces, self.seconds, self.schedule = pieces, seconds, list(schedule)
        self.baseline_window = 60.0 if seconds > 120.0 else seconds / 2
        self.memory_first = self.memory_peak = 0
        self.faults: Counter[str] = Counter()
        self.started = time.monotonic()
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(1.0):
            now = time.monotonic() - self.started
            while self.schedule and now >= self.schedule[0][0] * self.seconds:
                _, what = self.schedule.pop(0)
                verb, name = what.split()
                print(f"{now:7.1f} s: {what}", flush=True)
                if verb in ("kill", "restart"):
                    self.pieces.kill(name)
                if verb in ("start", "restart"):
                    self.pieces.start(name)
                self.faults[verb] += 1
            self.pieces.check()
            memory = self.pieces.memory_kb()
            self.memory_peak = max(self.memory_peak, memory)
            if now <= self.baseline_window:
                self.memory_first = max(self.memory_first, memory)


FAULTS = [(0.20, "kill op_0"), (0.35, "kill discovery"), (0.38, "start discovery"), (0.55, "restart router")]
FAULTS += [(0.70, "start op_0")]


def soak(minutes: float, faults: bool, folder: Path) -> dict[str, object]:
    seconds = minutes * 60.0
    rng = np.random.default_rng(0)
    pieces = Pieces(folder)
    pool = load_pool(folder / "pool.toml", load_campus(CAMPUS))
    counts: Counter[str] = Counter()
    published = 0
    started = time.monotonic()
    watcher = Watcher(pieces, seconds, FAULTS if faults else [])
    watcher.start()
    auth = pieces.credentials.auth(RUN, "agents")
    with open_session(TransportConfig(mode="client", connect=(pieces.router_ep,), auth=auth)) as session:
        backend = ZenohBackend(session, RUN, timeout_s=1.0)
        if not backend.wait_alive(pool.ids, 30.0):
            raise SystemExit("the operators did not come up")
        authority = PoolAuthority(pool, seed=0, backend=backend)
        publishers = {f"robot_{k}": RecordPublisher(session, RUN, f"robot_{k}", resend_after_s=1.0) for k in range(16)}
        client = DiscoveryClient(session, RUN)
        episode = 0
        while time.monotonic() - started < seconds:
            authority.reset()
            for step in range(STEPS_PER_EPISODE):
                for robot_index, (robot, publisher) in enumerate(publishers.items()):
                    door = bool(rng.random() < 0.5)
                    features = (DOORS if door else CROSSWALKS)[int(rng.integers(len(DOORS if door else CROSSWALKS)))]
                    level = int(rng.integers(1, 3))
                    action = "open" if door else "cross"
                    query = FeedbackQuery(
                        run=RUN,
                        robot=robot,
                        robot_index=robot_index,
                        episode=episode,
                        step=step,
                        action=action,
                        level=level,
                        features=features,
                    )
                    answer = authority.request(query)
                    counts[f"answers_{answer.status}"] += 1
                    if answer.status == "ok" and answer.signal is not None and answer.operator is not None:
                        publisher.publish(
                            FeedbackRecord(
                                record_id=FeedbackRecord.new_id(RUN, robot, episode, step),
                                robot=robot,
                                operator=answer.operator,
                                episode=episode,
                                step=step,
                                action=action,
                                level=level,
                                signal=answer.signal,
                                features=features,
                                run=RUN,
                            )
                        )
                        published += 1
            deadline = time.monotonic() + 60.0
            for publisher in publishers.values():
                if not publisher.flush(max(deadline - time.monotonic(), 0.0)):
                    counts["flush_failures"] += 1
                    print(f"not acknowledged: {publisher.missing()}")
            try:
                client.step(episode, expected_records=published, timeout_s=30.0)
                counts["steps_ok"] += 1
            except MulticasError as err:
                counts["steps_failed"] += 1
                print(f"step {episode} failed: {err}")
            episode += 1
        for publisher in publishers.values():
            publisher.flush(60.0)
            counts["resent"] += publisher.resent
            publisher.close()
        client.close()
        backend.close()
    watcher.done.set()
    watcher.join()
    pieces.check()
    exits = pieces.stop()
    memory_first, memory_peak = watcher.memory_first, watcher.memory_peak
    counts.update({f"fault_{verb}": n for verb, n in watcher.faults.items()})
    with sqlite3.connect(folder / "feedback.sqlite") as conn:
        stored, distinct = conn.execute("SELECT COUNT(*), COUNT(DISTINCT record_id) FROM feedback").fetchone()
    result: dict[str, object] = dict(counts)
    result.update(
        minutes=minutes,
        faults=faults,
        episodes=episode,
        records_produced=published,
        records_stored=int(distinct),
        records_lost=published - int(distinct),
        unexpected_exits=pieces.unexpected_exits,
        exit_codes=exits,
        memory_first_window_mb=round(memory_first / 1024, 1),
        memory_peak_mb=round(memory_peak / 1024, 1),
        memory_growth_pct=round(100 * (memory_peak / memory_first - 1), 1) if memory_first else None,
        seconds=round(time.monotonic() - started, 1),
    )
    result["ok"] = bool(
        published > 0
        and stored == distinct == published
        and pieces.unexpected_exits == 0
        and all(code == 0 for code in exits.values())
        and memory_peak <= 1.10 * memory_first
    )
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("minutes", nargs="?", type=float, default=None, help="how long (default 1)")
    parser.add_argument("--minutes", dest="minutes_flag", type=float, default=None, help="the same, as a flag")
    parser.add_argument("--no-faults", action="store_true", help="no kills and restarts")
    args = parser.parse_args()
    minutes = args.minutes_flag or args.minutes or 1.0
    zenoh.init_log_from_env_or("error")
    with tempfile.TemporaryDirectory() as folder:
        result = soak(minutes, not args.no_faults, Path(folder))
    for key, value in result.items():
        print(f"{key:>24}: {value}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
