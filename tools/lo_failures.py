"""Where a robot is not level-optimal at the end of a run, and why: a truth-side diagnostic.

Runs ``multicas run`` in process (memory transport) and, for one robot at the end, scores obstacle
level-optimality over every office as goal (the metric of ``metrics.csv`` scores only the episode's goal)
twice: on the levels the robot would use (:meth:`multicas.agent.CASAgent.policy`, as ``metrics.csv``: its
plan, exploration's optimism and directed questions included where it acts on them) and on the plan its
estimate alone gives (its learned lambda, same kappa). Then it lists the robot's contexts (its own active
features) where the robot misses chi, with the cause (a context that hides a feature the robot lacks mixes
states of different chi and truth: a row shows its first missed state's, and every cause seen in it):

* ``exploration``: the estimate's plan is level-optimal there; what the robot does (optimism, a question)
  is not;
* ``kappa``: no level-optimal level is allowed by the robot's kappa;
* ``estimate``: the learned lambda itself leads to another level, in a context with answers;
* ``unasked``: the same in a context nobody has answered at either level (a door no route of the run
  passed): only the profile's generalisation from other contexts speaks for it.

The operators' true rules are read here only to measure (like :mod:`multicas.runtime.evaluation`); nothing
is handed back to a robot.

Usage: ``python tools/lo_failures.py [--campus reference] [--pool paper] [--robots 1] [--episodes 400]
[--seed 0] [--competence shared] [--discovery shared] [--profile ga2m] [--robot 0] [--top 20]`` (the other run
settings are ``multicas run``'s defaults, and so are these three unless given).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from multicas.agent import CASAgent
from multicas.campus import Campus, load_campus
from multicas.competence import obstacle_level_hits
from multicas.domain import kind_features
from multicas.errors import MulticasError
from multicas.runtime import RunConfig, RunResult, run
from multicas.runtime.evaluation import Evaluator
from multicas.runtime.robots import LocalRobots, build_local
from multicas.types import N_LEVELS
from operators.pool import OperatorPool, load_pool


@dataclass(frozen=True, slots=True)
class Miss:
    """One complete obstacle state (and goal) where the robot's plan misses chi."""

    chi: tuple[int, ...]
    level: int
    kappa: int
    answers: tuple[int, int]
    estimate: tuple[float, float]
    planning: tuple[float, float]
    truth: tuple[float, float]
    cause: str


def diagnose(
    agent: CASAgent, campus: Campus, pool: OperatorPool
) -> tuple[float, float, dict[tuple[str, ...], list[Miss]], int]:
    """(LO of the plan, LO of the estimate's plan, misses per robot context, obstacle states scored)."""
    evaluator = Evaluator(campus, pool, agent.settings.costs)
    complete = evaluator.complete
    projection = evaluator.projection(agent.domain)
    obstacle_actions = complete.obstacle_action[complete.obstacle_states]
    belief = agent.belief
    hits_plan = hits_estimate = scored = 0
    misses: dict[tuple[str, ...], list[Miss]] = defaultdict(list)
    for goal in campus.offices.values():
        truth = evaluator.competence(agent.index, goal)
        states, actions, levels, ok_plan = obstacle_level_hits(
            truth, projection, agent.policy(agent.plan_for(goal)), obstacle_actions, complete.heading_occurs
        )
        *_, ok_estimate = obstacle_level_hits(
            truth, projection, agent.plan_for(goal, belief.mean), obstacle_actions, complete.heading_occurs
        )
        hits_plan += int(ok_plan.sum())
        hits_estimate += int(ok_estimate.sum())
        scored += states.size
        robot = projection[states]
        every_level = np.arange(N_LEVELS)
        for i in np.flatnonzero(~ok_plan):
            s, a, r = int(states[i]), int(actions[i]), int(robot[i])
            optimal = truth.level_optimal(np.full(N_LEVELS, s), np.full(N_LEVELS, a), every_level)
            chi = tuple(int(level) for level in np.flatnonzero(optimal))
            kappa = int(agent.allowed_levels[r, a])
            answers = (int(belief.answers[r, a, 0]), int(belief.answers[r, a, 1]))
            cause = "exploration" if ok_estimate[i] else "kappa" if min(chi) > kappa else "estimate"
            if cause == "estimate" and answers == (0, 0):
                cause = "unasked"
            features, kind = agent.domain.features(r), str(complete.kind(s))
            read = kind_features(agent.domain.active, kind)  # what the robot's context distinguishes
            key = (kind, *(f"{k}={features[k]}" for k in read if k != "state"))
            misses[key].append(
                Miss(
                    chi=chi,
                    level=int(levels[i]),
                    kappa=kappa,
                    answers=answers,
                    estimate=(float(belief.mean[r, a, 0]), float(belief.mean[r, a, 1])),
                    planning=(float(agent.feedback[r, a, 0]), float(agent.feedback[r, a, 1])),
                    truth=(float(truth.true_feedback[s, a, 0]), float(truth.true_feedback[s, a, 1])),
                    cause=cause,
                )
            )
    if scored == 0:
        return float("nan"), float("nan"), misses, 0
    return hits_plan / scored, hits_estimate / scored, misses, scored


def run_and_keep(config: RunConfig) -> tuple[RunResult, LocalRobots]:
    """Run ``config`` in this process and keep its robots (the run is the same as without keeping them)."""
    kept: list[LocalRobots] = []

    def robots(config: RunConfig, campus: Campus, pool: OperatorPool, run_name: str, names: list[str]) -> LocalRobots:
        kept.append(build_local(config, campus, pool, run_name, names))
        return kept[-1]

    return run(config, progress=False, robots_factory=robots), kept[0]


def _pair(values: tuple[float, float]) -> str:
    return f"{values[0]:.2f}/{values[1]:.2f}"


def report(lo_plan: float, lo_estimate: float, misses: dict[tuple[str, ...], list[Miss]], scored: int, top: int) -> str:
    """The diagnosis as text: the two scores, the share of misses per cause, the worst contexts."""
    lines = [
        f"obstacle level-optimality over every goal: plan {lo_plan:.1%}, estimate's plan {lo_estimate:.1%} "
        f"({scored} obstacle states x goals scored)"
    ]
    by_cause: dict[str, int] = defaultdict(int)
    for rows in misses.values():
        for row in rows:
            by_cause[row.cause] += 1
    if scored:
        causes = ", ".join(f"{c} {n / scored:.1%}" for c, n in sorted(by_cause.items()))
        lines.append(f"misses by cause: {causes or 'none'}")
    lines.append("share  context  chi  level  kappa  answers(l1,l2)  estimate  planning  truth  cause")
    ranked = sorted(misses.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    for key, rows in ranked[:top]:
        first = rows[0]
        causes = "+".join(sorted({m.cause for m in rows}))
        chi = "/".join(str(c) for c in first.chi)
        lines.append(
            f"{len(rows) / scored:5.1%}  {' '.join(key)}  {chi}  {first.level}  {first.kappa}  "
            f"{first.answers[0]},{first.answers[1]}  {_pair(first.estimate)}  {_pair(first.planning)}  "
            f"{_pair(first.truth)}  {causes}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lo_failures", description=__doc__.split("\n\n")[0])
    parser.add_argument("--campus", default="reference")
    parser.add_argument("--pool", default="paper")
    parser.add_argument("--robots", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    run_defaults = RunConfig()  # what the flags below leave as `multicas run` has it
    parser.add_argument("--competence", default=run_defaults.competence, help="shared or per-robot")
    parser.add_argument("--discovery", default=run_defaults.discovery, help="shared or per-robot")
    parser.add_argument("--profile", default=run_defaults.profile, help="ga2m or counts")
    parser.add_argument("--robot", type=int, default=0, help="which robot to diagnose")
    parser.add_argument("--top", type=int, default=20, help="how many contexts to list")
    args = parser.parse_args(argv)
    try:
        config = RunConfig(
            campus=args.campus,
            pool=args.pool,
            robots=args.robots,
            episodes=args.episodes,
            seed=args.seed,
            competence=args.competence,
            discovery=args.discovery,
            profile=args.profile,
            transport="memory",
        )
        if not 0 <= args.robot < args.robots:
            raise MulticasError(f"--robot: expected 0..{args.robots - 1}, got {args.robot}")
        result, local = run_and_keep(config)
        campus = load_campus(config.campus)
        pool = load_pool(config.pool, campus)
    except MulticasError as err:
        print(f"lo_failures: {err}", file=sys.stderr)
        return 2
    agent = list(local.agents.values())[args.robot]
    features = sorted({str(d["features"]) for d in result.discoveries})
    print(
        f"run: {args.campus}, pool {args.pool}, seed {args.seed}, {args.episodes} episodes; discovered: "
        f"{', '.join(features) or 'nothing'}"
    )
    print(report(*diagnose(agent, campus, pool), top=args.top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
