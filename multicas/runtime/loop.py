"""The episode loop of a run: the env steps the robots, the agents act and learn, discovery runs after
every episode, and the truth-side evaluator scores each robot's plan at the start of every episode."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from envs import parallel_env
from multicas.agent import AgentSettings, CASAgent, EpisodeStats, format_features
from multicas.campus import Campus, load_campus
from multicas.consistency import operator_consistency
from multicas.errors import ConfigError
from multicas.exploration import ExploreSettings
from multicas.profiles import make_profile_factory
from multicas.runtime.config import RunConfig
from multicas.runtime.evaluation import BASELINES, Evaluator, PlanScores
from multicas.runtime.outputs import MetricsRow, RunResult, write_outputs
from multicas.runtime.progress import Progress
from multicas.runtime.wiring import Wiring
from operators.pool import load_pool


@dataclass(frozen=True, slots=True)
class EpisodeStart:
    """A robot at the start of an episode: its task, its active features, its plan's scores and V(s0).

    ``task_regret`` is the mean regret over every task (at checkpoints; NaN otherwise).
    """

    scores: PlanScores
    expected_cost: float
    features: str
    start: str
    goal: str
    task_regret: float = float("nan")


@dataclass(slots=True)
class EpisodeTotals:
    """A robot's sums over the executions (trials) of one episode."""

    incurred: float = 0.0
    signals: int = 0
    wait_steps: int = 0
    steps: int = 0
    reached_goal: int = 0

    def add(self, stats: EpisodeStats) -> None:
        """Add one execution's statistics."""
        self.incurred += stats.incurred_cost
        self.signals += stats.signals
        self.wait_steps += stats.wait_steps
        self.steps += stats.steps
        self.reached_goal += int(stats.reached_goal)


def metrics_row(
    episode: int, robot: str, start: EpisodeStart, totals: EpisodeTotals, trials: int, signals_total: int
) -> MetricsRow:
    """The ``metrics.csv`` row of one robot and episode (means over the ``trials`` executions)."""
    return {
        "episode": episode,
        "robot": robot,
        "policy_regret": start.scores.regret,
        "level_optimality_obstacle": start.scores.obstacle,
        "policy_regret_tasks": start.task_regret,
        "level_optimality_all": start.scores.all_states,
        "level_optimality_visited": start.scores.visited,
        "expected_cost": start.expected_cost,
        "incurred_cost": totals.incurred / trials,
        "signals": totals.signals,
        "signals_cumulative": signals_total,
        "active_features": start.features,
        "operator_wait_steps": totals.wait_steps,
        "steps": totals.steps,
        "reached_goal": totals.reached_goal / trials,
        "start": start.start,
        "goal": start.goal,
    }


def baseline_row(episode: int, robot: str, baseline: str, scores: PlanScores) -> MetricsRow:
    """The ``baselines.csv`` row of a never-learning baseline on a robot's task."""
    return {
        "episode": episode,
        "robot": robot,
        "baseline": baseline,
        "policy_regret": scores.regret,
        "level_optimality_obstacle": scores.obstacle,
        "level_optimality_all": scores.all_states,
    }


def _office_letter(campus: Campus, cell: Sequence[int]) -> str:
    for letter, at in campus.offices.items():
        if at == (int(cell[0]), int(cell[1])):
            return letter
    raise ConfigError(f"{campus.source}: cell {tuple(cell)} is not an office")


def run(config: RunConfig, *, progress: bool = True, name: str = "") -> RunResult:
    """Run ``config`` end to end and (if ``config.out``) write its output folder.

    Seeds: the root seed is split (``SeedSequence.spawn``) into the env's stream, one stream kept for
    compatibility of the split, the discovery engines' stream and one stream per robot. The operators'
    answers are keyed on (seed, operator, robot, episode, step) with the run's own seed, so that
    operators served by another process (``multicas operators --seed S``) answer exactly alike.

    Raises:
        ConfigError: for bad input (campus, pool, flags), before anything is written.
    """
    started = time.perf_counter()
    campus = load_campus(config.campus)
    pool = load_pool(config.pool, campus)
    tasks = config.fixed_tasks(campus)
    settings = AgentSettings(explore=ExploreSettings(mode=config.explore))
    run_name = name or config.run_id or f"{campus.name}-s{config.seed}"
    root = np.random.SeedSequence(config.seed)
    env_seq, _unused, discovery_seq, *agent_seqs = root.spawn(3 + config.robots)
    env_seed = int(env_seq.generate_state(1)[0] & 0x7FFFFFFF)

    wiring = Wiring(config, campus, pool, run_name, config.seed, discovery_seq)
    try:
        env = parallel_env(
            campus=campus,
            n_robots=config.robots,
            max_cycles=config.max_cycles,
            tasks=tasks,
            authority=wiring.authority,
            run=run_name,
            costs=settings.costs,
        )
        names = list(env.possible_agents)
        agents = {
            agent_name: CASAgent(
                agent_name,
                i,
                campus,
                settings=settings,
                run=run_name,
                rng=np.random.default_rng(agent_seqs[i]),
                profile_factory=make_profile_factory(
                    config.profile,
                    int(agent_seqs[i].generate_state(1)[0] >> 1),
                    search=True,
                    operator_model=config.operator_model,
                ),
            )
            for i, agent_name in enumerate(names)
        }
        evaluator = Evaluator(campus, pool, settings.costs)
        for agent in agents.values():
            evaluator.make_baseline(agent, config.learner)
        visited: dict[str, set[int]] = {a: set() for a in names}
        result = RunResult(config=config)
        bar = Progress(config.episodes, enabled=progress)
        first = True
        for episode in range(config.episodes):
            episode_tasks: list[tuple[str, str]] | None = None
            totals = {a: EpisodeTotals() for a in names}
            begin: dict[str, EpisodeStart] = {}
            for trial in range(config.trials):
                number = episode * config.trials + trial
                options: dict[str, object] = {"episode": number}
                if episode_tasks is not None:
                    options["tasks"] = episode_tasks
                _, infos = env.reset(seed=env_seed if first else None, options=options)
                first = False
                if episode_tasks is None:
                    episode_tasks = [
                        (_office_letter(campus, infos[a]["start"]), _office_letter(campus, infos[a]["goal"]))
                        for a in names
                    ]
                poses = {a: infos[a]["pose"] for a in names}
                for i, a in enumerate(names):
                    agent = agents[a]
                    goal = infos[a]["goal"]
                    agent.begin_episode(number, poses[a], goal, infos[a]["globals"])
                    here = evaluator.complete_state(poses[a], infos[a]["globals"])
                    visited[a].add(here)
                    if trial == 0:
                        checkpoint = config.checkpoint_every > 0 and (
                            episode % config.checkpoint_every == 0 or episode == config.episodes - 1
                        )
                        begin[a] = EpisodeStart(
                            scores=evaluator.score(agent, goal, here, visited[a]),
                            expected_cost=agent.stats.expected_cost,
                            features=format_features(agent.active),
                            start=episode_tasks[i][0],
                            goal=episode_tasks[i][1],
                            task_regret=evaluator.task_regret(agent) if checkpoint else float("nan"),
                        )
                        for baseline in BASELINES:
                            scored = evaluator.score_baseline(baseline, agent.index, goal, here, visited[a])
                            result.baselines.append(baseline_row(episode, a, baseline, scored))
                while env.agents:
                    actions = {a: agents[a].act(poses[a]) for a in env.agents}
                    _, rewards, _, _, step_infos = env.step(actions)
                    for a in actions:
                        info = step_infos[a]
                        record = agents[a].observe(info, float(rewards[a]))
                        poses[a] = info["pose"]
                        visited[a].add(evaluator.complete_state(poses[a], info["globals"]))
                        if record is not None:
                            wiring.publish(record)
                for a in names:
                    totals[a].add(agents[a].stats)
            for a in names:
                agents[a].end_episode()
            result.discoveries.extend(wiring.discover(episode, agents))
            for a in names:
                result.metrics.append(
                    metrics_row(episode, a, begin[a], totals[a], config.trials, agents[a].signals_total)
                )
            mean_regret = float(np.mean([begin[a].scores.regret for a in names]))
            mean_lo = float(np.mean([begin[a].scores.obstacle for a in names]))
            bar.update(episode + 1, f"regret {mean_regret:.3f} LO obstacle {mean_lo:.3f}")
        result.operators = wiring.authority.stats()
        result.records = list(wiring.records)
        result.consistency, result.pool_alpha = operator_consistency(
            campus, wiring.records, config.operator_model == "mixture"
        )
        result.wall_s = time.perf_counter() - started
        if config.out:
            result.out = write_outputs(result, campus, pool, wiring.save_records)
        return result
    finally:
        wiring.close()
