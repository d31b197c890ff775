"""Throughput of the campus delivery env: robot-steps per second with an instant authority.

Random legal actions (uniform over the action mask, so three quarters of them involve the human and
call the authority), episodes of ``max_cycles`` steps on the large campus. Actions are drawn from
pre-generated random numbers; the timed figure (``robot_steps_per_s``) counts only the time spent
inside ``env.step`` and ``env.reset``; ``loop_robot_steps_per_s`` includes choosing the actions.

Run: ``python benchmarks/env.py [--campus large] [--steps 20000]``. The last line is one JSON object;
the target is >= 20,000 robot-steps/s with 4 robots.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from envs import env as aec_env
from envs import parallel_env

TARGET = 20_000.0


def measure(campus: str, n_robots: int, total_steps: int, seed: int = 0) -> dict[str, float]:
    """Step a ``n_robots`` env with random legal actions for ``total_steps`` env steps."""
    env = parallel_env(campus=campus, n_robots=n_robots, max_cycles=200)
    rng = np.random.default_rng(seed)
    uniforms = rng.random(total_steps * n_robots + 1).tolist()
    k = 0
    env_time = 0.0
    robot_steps = 0
    queries = 0
    loop_start = time.perf_counter()
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    env_time += time.perf_counter() - t0
    for _ in range(total_steps):
        if not env.agents:
            t0 = time.perf_counter()
            obs, _ = env.reset()
            env_time += time.perf_counter() - t0
        actions = {}
        for agent in env.agents:
            legal = np.flatnonzero(obs[agent]["action_mask"])
            actions[agent] = int(legal[int(uniforms[k] * len(legal))])
            k += 1
        t0 = time.perf_counter()
        obs, _, _, _, infos = env.step(actions)
        env_time += time.perf_counter() - t0
        robot_steps += len(actions)
        queries += sum(1 for info in infos.values() if info["status"] is not None)
    loop_time = time.perf_counter() - loop_start
    return {
        "robots": n_robots,
        "env_steps": total_steps,
        "robot_steps": robot_steps,
        "queries": queries,
        "robot_steps_per_s": robot_steps / env_time,
        "loop_robot_steps_per_s": robot_steps / loop_time,
        "env_seconds": env_time,
    }


def measure_aec(campus: str, n_robots: int, total_turns: int, seed: int = 0) -> float:
    """Robot-steps per second through the AEC wrapper (``parallel_to_aec``), whole loop timed."""
    env = aec_env(campus=campus, n_robots=n_robots, max_cycles=200)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    turns = 0
    start = time.perf_counter()
    while turns < total_turns:
        for _agent in env.agent_iter():
            obs, _, terminated, truncated, _ = env.last()
            if terminated or truncated:
                action = None
            else:
                legal = np.flatnonzero(obs["action_mask"])
                action = int(legal[int(rng.random() * len(legal))])
                turns += 1
            env.step(action)
        env.reset()
    return turns / (time.perf_counter() - start)


def main() -> None:
    """Measure 1, 4 and 16 robots and print the result (last line JSON)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campus", default="large")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per robot count")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many runs per robot count")
    args = parser.parse_args()
    results = {}
    for n in (1, 4, 16):
        runs = [measure(args.campus, n, max(1, args.steps // max(1, n // 4)), seed=r) for r in range(args.repeats)]
        best = max(runs, key=lambda r: r["robot_steps_per_s"])
        results[str(n)] = best
        print(
            f"{n:>2} robots: {best['robot_steps_per_s']:>9,.0f} robot-steps/s in env.step "
            f"({best['loop_robot_steps_per_s']:,.0f} with action choice), {best['queries']} authority calls"
        )
    aec4 = max(measure_aec(args.campus, 4, args.steps, seed=r) for r in range(args.repeats))
    print(f" 4 robots through parallel_to_aec: {aec4:,.0f} robot-steps/s (whole loop)")
    rate4 = results["4"]["robot_steps_per_s"]
    summary = {
        "benchmark": "env",
        "campus": args.campus,
        "authority": "ApproveAll",
        "target_robot_steps_per_s_4_robots": TARGET,
        "robot_steps_per_s": {n: round(r["robot_steps_per_s"]) for n, r in results.items()},
        "loop_robot_steps_per_s": {n: round(r["loop_robot_steps_per_s"]) for n, r in results.items()},
        "aec_loop_robot_steps_per_s_4_robots": round(aec4),
        "meets_target": rate4 >= TARGET,
        "python": platform.python_version(),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
