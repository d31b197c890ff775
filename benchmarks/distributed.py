"""Benchmark: a run as processes over one router, with authentication and access control and without.

Part 1, the whole run: ``multicas launch`` topologies (a router, one operators process per operator of a
4-operator pool, the discovery service as a process, the world, and 16 agent processes of one robot each),
on the large campus with counts profiles, alternately secure (credentials, access control) and
``--insecure``. Measured from each run's own ``config.json`` and ``metrics.csv``: env steps per second (an
env step moves every robot still on its way) from the world's first reset to its end (``world_steps_per_s``:
resets, the starts scored by the world and discovery steps included; start-up of the processes excluded) and
over the run's wall time (world start-up included), robot steps per second, and the action round trip
(the world publishes a step's observations -> every live robot's action is in; p50/p99 over the run's steps),
and the stepping rate (env steps per second of the steps themselves: a round, the env's step and the world's
bookkeeping, without resets, scoring and discovery).

Part 2, the transport alone (sessions in this process, clients of one router): the feedback round trip
through the router (p50/p99, 2000 requests after a warm-up) and feedback records per second into the
discovery service's SQLite store, secure vs insecure.

Part 3, Zenoh alone (``--acl-only``): a bare ``get`` through the router to a queryable, 1000 after a warm-up,
with no authentication, authentication only, and authentication with the run's access control (p50/p99).

With ``--cpu``, part 1 also reports where the CPU goes: every launched piece's CPU time (all its threads, from
``/proc``, sampled every 20 ms) within the world's measured window (``config.json``'s ``world.window_monotonic``),
per role (agents, world, router, operators, discovery), in ms per env step (``cpu_ms_per_step_*``). Sampling
costs a little CPU itself, so the throughput of such runs is not comparable with runs without it.

Every launch also reports ``loop_s``, the seconds of a fixed pure-Python loop timed just before it (2 million
additions): this VM's speed moved by up to 1.6x within an hour, and the same code's figures with it, so a rate is
only comparable with another next to its ``loop_s``.

Usage: ``python benchmarks/distributed.py [--episodes 6] [--repeats 2] [--warmup 1] [--requests 2000]
[--records 20000] [--agent-processes 16] [--cpu]``. Before the measured pairs, ``--warmup`` unmeasured one-episode
launches of each mode warm the caches: in a process that launched nine runs, the first was the slowest of all
(39.7 world steps/s against 58.9 and 67.0 for the next two of the same mode), and the first measured launch
used to be a secure one, which biased the ratio against security.
The last printed line is one JSON object.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from multicas.campus import load_campus
from multicas.discovery.service import DiscoveryService
from multicas.feedback import FeedbackRecord
from multicas.messages import FeedbackQuery
from multicas.runtime.config import RunConfig
from multicas.runtime.launch import Launch, Topology
from multicas.store import FeedbackStore
from multicas.transport import RecordPublisher, ZenohBackend, free_port, keys, loopback_endpoint, open_session
from multicas.transport.config import TransportConfig, wait_until
from multicas.transport.security import Auth, generate_credentials, identities
from operators.pool import load_pool
from operators.service import OperatorService

CAMPUS = "large"
ROBOTS = 16
#: The four operators of the benchmark (a pool file next to this script).
POOL = (Path(__file__).parent / "four_operators.toml").read_text(encoding="utf-8")
DOOR = {
    "region": "b1",
    "size": "small",
    "color": "red",
    "mechanism": "push",
    "state": "closed",
    "time_of_day": "morning",
}


class CpuSampler(threading.Thread):
    """The CPU time (user + system, every thread) of a launch's pieces, sampled on the monotonic clock (Linux)."""

    TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

    def __init__(self, job: Launch, every_s: float = 0.02) -> None:
        super().__init__(daemon=True)
        self.job, self.every_s = job, every_s
        self.samples: dict[int, tuple[str, list[float], list[float]]] = {}  # pid -> (role, times, cpu seconds)
        self.stopped = threading.Event()

    @staticmethod
    def role(name: str) -> str:
        return "agents" if name.startswith("agent") else name.split("-")[0]

    def _cpu(self, pid: int) -> float | None:
        try:
            text = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return None
        fields = text[text.rfind(")") + 2 :].split()  # the command name may hold spaces and brackets
        return (int(fields[11]) + int(fields[12])) / self.TICKS

    def run(self) -> None:
        while not self.stopped.is_set():
            pieces = [(self.role(n), p.pid) for n, p in list(self.job.pieces.items())]
            if self.job.run is not None:
                pieces.append(("world", self.job.run.pid))
            for role, pid in pieces:
                cpu = self._cpu(pid)
                if cpu is not None:
                    _, times, values = self.samples.setdefault(pid, (role, [], []))
                    times.append(time.monotonic())
                    values.append(cpu)
            self.stopped.wait(self.every_s)

    def between(self, start: float, end: float) -> dict[str, float]:
        """CPU seconds per role from ``start`` to ``end`` (interpolated between samples)."""
        out: dict[str, float] = defaultdict(float)
        for role, times, values in self.samples.values():
            at = np.interp([start, end], times, values, left=values[0], right=values[-1])
            out[role] += float(at[1] - at[0])
        return dict(out)


def loop_seconds(iterations: int = 2_000_000) -> float:
    """Seconds of a fixed pure-Python loop: how fast the machine is at the moment (see the module docstring)."""
    start = time.perf_counter()
    total = 0
    for i in range(iterations):
        total += i
    return time.perf_counter() - start


def whole_run(
    folder: Path, *, secure: bool, episodes: int, tag: str, processes: int = ROBOTS, cpu: bool = False
) -> dict[str, float]:
    out = folder / tag
    config = RunConfig(
        campus=CAMPUS,
        pool=str(folder / "pool.toml"),
        robots=ROBOTS,
        episodes=episodes,
        profile="counts",
        seed=0,
        max_cycles=200,
        out=str(out),
        run_id=tag,
        insecure=not secure,
    )
    topology = Topology(run=config, operators=tuple((f"op_{k}",) for k in range(4)), agent_processes=processes)
    job = Launch(topology)
    sampler = CpuSampler(job) if cpu else None
    loop_s = loop_seconds()
    try:
        if sampler is not None:
            sampler.start()
        job.start()
        code = job.supervise()
    finally:
        if sampler is not None:
            sampler.stopped.set()
            sampler.join()
        job.stop()
    if code != 0:
        raise SystemExit(f"{tag}: the launched run exited {code}")
    body = json.loads((out / "config.json").read_text())
    wall, world = float(body["wall_s"]), body["world"]
    per_episode: dict[str, list[int]] = defaultdict(list)
    with (out / "metrics.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            per_episode[row["episode"]].append(int(row["steps"]))
    env_steps = sum(max(v) for v in per_episode.values())
    robot_steps = sum(sum(v) for v in per_episode.values())
    used: dict[str, float] = {}
    if sampler is not None:
        start, end = world["window_monotonic"]
        used = {
            f"cpu_ms_per_step_{role}": 1000 * cpu_s / env_steps for role, cpu_s in sampler.between(start, end).items()
        }
        used["cpu_ms_per_step_all"] = sum(used.values())
    return {
        **used,
        "wall_s": wall,
        "env_steps": env_steps,
        "env_steps_per_s": env_steps / wall,
        "world_steps_per_s": float(world["steps_per_s"]),
        "robot_steps_per_s": robot_steps / wall,
        "action_round_ms_p50": float(world["round_ms_p50"]),
        "action_round_ms_p99": float(world["round_ms_p99"]),
        "missed_actions": float(world["missed_actions"]),
        "stepping_steps_per_s": float(world["stepping_steps_per_s"]),
        "agent_processes": float(len(world["agent_processes"])),
        "loop_s": loop_s,
    }


def transport(folder: Path, *, secure: bool, requests: int, records: int) -> dict[str, float]:
    run = "bench-sec" if secure else "bench-insec"
    table = generate_credentials(folder / f"credentials-{run}", identities(ROBOTS), overwrite=True) if secure else None

    def config(role: str, **kw: object) -> TransportConfig:
        return TransportConfig(auth=None if table is None else table.auth(run, role), **kw)  # type: ignore[arg-type]

    endpoint = loopback_endpoint(free_port())
    pool = load_pool(folder / "pool.toml", load_campus(CAMPUS))
    with (
        open_session(config("router", mode="router", listen=(endpoint,))),
        open_session(config("operators", mode="client", connect=(endpoint,))) as ops,
        open_session(config("discovery", mode="client", connect=(endpoint,))) as disc,
        open_session(config("agents", mode="client", connect=(endpoint,))) as robots,
        OperatorService(ops, pool, run=run, seed=0),
        FeedbackStore(folder / f"{run}.sqlite") as store,
        DiscoveryService(disc, store, run=run, on_step=None),
        ZenohBackend(robots, run, timeout_s=2.0) as backend,
    ):
        if not backend.wait_alive(pool.ids, 10.0):
            raise SystemExit("operators did not come up")
        times = []
        for i in range(requests + 200):
            q = FeedbackQuery(
                run=run, robot="robot_0", robot_index=0, episode=0, step=i, action="open", level=1, features=DOOR
            )
            t = time.perf_counter()
            answer = backend.ask(f"op_{i % 4}", q)
            if i >= 200:
                times.append(time.perf_counter() - t)
            if answer.status != "ok":
                raise SystemExit(f"operator answer {answer.status}: {answer.reason}")
        publishers = [RecordPublisher(robots, run, f"robot_{k}") for k in range(ROBOTS)]
        for p in publishers:
            p.wait_matched(10.0)
        batch = [
            FeedbackRecord(
                record_id=FeedbackRecord.new_id(run, f"robot_{i % ROBOTS}", 0, i),
                robot=f"robot_{i % ROBOTS}",
                operator="op_0",
                episode=0,
                step=i,
                action="open",
                level=1,
                signal="approve",
                features=DOOR,
                run=run,
            )
            for i in range(records)
        ]
        start = time.perf_counter()
        for r in batch:
            publishers[int(r.robot.split("_")[1])].publish(r)
        for p in publishers:
            p.flush(60.0)
        rate = records / (time.perf_counter() - start)
        stored = store.count()
        for p in publishers:
            p.close()
    ms = np.array(times) * 1000
    return {
        "rtt_p50_ms": float(np.percentile(ms, 50)),
        "rtt_p99_ms": float(np.percentile(ms, 99)),
        "records_per_s": rate,
        "records_stored": stored,
    }


def zenoh_rtt(folder: Path, kind: str, gets: int = 1000) -> tuple[float, float]:
    """p50/p99 ms of a bare get through a router: kind "none", "auth" (no ACL) or "acl" (the run's ACL)."""
    table = generate_credentials(folder / "credentials-rtt", identities(4), overwrite=True)

    def auth(role: str) -> Auth | None:
        if kind == "none":
            return None
        full = table.auth("rtt", role)
        return full if kind == "acl" else replace(full, access_control=json.dumps({"enabled": False}))

    endpoint = loopback_endpoint(free_port())
    key = keys.operator_feedback("rtt", "op_0")

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(key, b"ok")

    times = []
    with (
        open_session(TransportConfig(mode="router", listen=(endpoint,), auth=auth("router"))),
        open_session(TransportConfig(mode="client", connect=(endpoint,), auth=auth("operators"))) as ops,
        open_session(TransportConfig(mode="client", connect=(endpoint,), auth=auth("agents"))) as robots,
    ):
        ops.declare_queryable(key, answer, complete=True)
        wait_until(lambda: any(r.ok is not None for r in robots.get(key, timeout=0.5)), 5.0)
        for i in range(gets + 200):
            start = time.perf_counter()
            replies = [r for r in robots.get(key, timeout=2.0) if r.ok is not None]
            if i >= 200:
                times.append(time.perf_counter() - start)
            if not replies:
                raise SystemExit(f"{kind}: no reply")
    ms = np.array(times) * 1000
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--requests", type=int, default=2000)
    parser.add_argument("--records", type=int, default=20000)
    parser.add_argument(
        "--agent-processes", type=int, default=ROBOTS, help="agent processes the 16 robots are split across"
    )
    parser.add_argument("--warmup", type=int, default=1, help="unmeasured launches of each mode before the pairs")
    parser.add_argument("--cpu", action="store_true", help="also report each role's CPU per env step (from /proc)")
    parser.add_argument("--transport-only", action="store_true", help="skip part 1 (the launched runs)")
    parser.add_argument("--acl-only", action="store_true", help="only part 3 (bare gets: none, auth, auth + ACL)")
    args = parser.parse_args()
    if args.acl_only:
        with tempfile.TemporaryDirectory() as tmp:
            samples: dict[str, list[tuple[float, float]]] = {"none": [], "auth": [], "acl": []}
            for _ in range(args.repeats):
                for kind, found in samples.items():
                    found.append(zenoh_rtt(Path(tmp), kind))
        result = {
            f"get_{q}_ms_{kind}": round(statistics.median(x[i] for x in found), 3)
            for kind, found in samples.items()
            for i, q in enumerate(("p50", "p99"))
        }
        print(json.dumps({**result, "repeats": args.repeats}))
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "pool.toml").write_text(POOL, encoding="utf-8")
        runs: dict[str, list[dict[str, float]]] = {"secure": [], "insecure": []}
        parts: dict[str, list[dict[str, float]]] = {"secure": [], "insecure": []}
        if not args.transport_only:
            for n in range(args.warmup):  # the first launch of a process is slow (cold caches): not measured
                for mode in ("insecure", "secure"):
                    whole_run(folder, secure=mode == "secure", episodes=1, tag=f"warmup-{mode}-{n}")
        for rep in range(args.repeats):
            for mode in ("secure", "insecure") if rep % 2 == 0 else ("insecure", "secure"):
                if not args.transport_only:
                    secure = mode == "secure"
                    tag = f"{mode}-{rep}"
                    result = whole_run(
                        folder,
                        secure=secure,
                        episodes=args.episodes,
                        tag=tag,
                        processes=args.agent_processes,
                        cpu=args.cpu,
                    )
                    runs[mode].append(result)
                    print(mode, "run", json.dumps(result))
                part = transport(folder, secure=mode == "secure", requests=args.requests, records=args.records)
                parts[mode].append(part)
                print(mode, "transport", json.dumps(part))

    def median(mode: str, table: dict[str, list[dict[str, float]]], key: str) -> float:
        return float(statistics.median(r[key] for r in table[mode]))

    summary = {
        f"{key}_{mode}": round(median(mode, table, key), 3)
        for table, keys in (
            (
                runs,
                (
                    "world_steps_per_s",
                    "stepping_steps_per_s",
                    "env_steps_per_s",
                    "robot_steps_per_s",
                    "action_round_ms_p50",
                    "action_round_ms_p99",
                    "missed_actions",
                    "loop_s",
                    *(k for k in (runs["secure"] or [{}])[0] if k.startswith("cpu_ms_per_step_")),
                ),
            ),
            (parts, ("rtt_p50_ms", "rtt_p99_ms", "records_per_s")),
        )
        if table["secure"]
        for key in keys
        for mode in ("secure", "insecure")
    }
    listed: dict[str, list[float]] = {}
    if runs["secure"]:
        summary["env_steps_secure_over_insecure"] = round(
            summary["env_steps_per_s_secure"] / summary["env_steps_per_s_insecure"], 3
        )
        summary["world_steps_secure_over_insecure"] = round(
            summary["world_steps_per_s_secure"] / summary["world_steps_per_s_insecure"], 3
        )
        # Pair by pair (each pair ran back to back, so it shares the machine's state of the moment).
        pairs = [
            s["world_steps_per_s"] / i["world_steps_per_s"]
            for s, i in zip(runs["secure"], runs["insecure"], strict=True)
        ]
        listed["world_steps_secure_over_insecure_pairs"] = [round(r, 3) for r in pairs]
        summary["world_steps_secure_over_insecure_pair_median"] = round(statistics.median(pairs), 3)
    summary["records_secure_over_insecure"] = round(
        summary["records_per_s_secure"] / summary["records_per_s_insecure"], 3
    )
    summary["robots"] = ROBOTS
    summary["agent_processes"] = args.agent_processes
    summary["episodes"] = args.episodes
    summary["repeats"] = args.repeats
    print(json.dumps({**summary, **listed}))


if __name__ == "__main__":
    main()
