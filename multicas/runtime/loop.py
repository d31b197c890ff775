"""The episode loop of a run: the env steps the robots, the agents act and learn, discovery runs after
every episode, and the truth-side evaluator scores each robot's plan at the start of every episode.

A run with an output folder keeps what it finished: every episode's rows are appended to the CSV files
and its records are in ``feedback.sqlite`` once the episode's discovery step is done; a resume point
follows (:mod:`multicas.runtime.resume`); however the run ends (done, SIGINT/SIGTERM, an operator
outage, an error), ``config.json`` records how and ``summary.md`` and the plots cover the finished episodes.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs import CampusDeliveryEnv, parallel_env
from multicas.agent import CASAgent
from multicas.campus import Campus, load_campus
from multicas.consistency import operator_consistency
from multicas.errors import ConfigError
from multicas.feedback import FeedbackRecord
from multicas.fleet import FleetBeliefs
from multicas.runtime.config import RunConfig
from multicas.runtime.evaluation import EpisodeStart, Evaluator, baseline_row
from multicas.runtime.folder import RESUME_FILE, RunFiles, check_resumable, prepare_out, stored_config, write_config
from multicas.runtime.guard import OutageGuard
from multicas.runtime.inputs import check_campus_for_run, check_pool_for_run
from multicas.runtime.outputs import (
    BASELINE_COLUMNS,
    DISCOVERY_COLUMNS,
    METRIC_COLUMNS,
    MetricsRow,
    RunResult,
    config_body,
    write_summary,
)
from multicas.runtime.progress import Progress
from multicas.runtime.resume import ResumePoint, ResumeWriter, load_point
from multicas.runtime.robots import EpisodeTotals, LocalRobots, Robots, agent_settings, build_local
from multicas.runtime.signals import StopRequest
from multicas.runtime.wiring import Engines, Wiring
from multicas.store import FeedbackStore
from multicas.types import AnswerStatus
from operators.pool import OperatorPool, load_pool

log = logging.getLogger(__name__)

#: The CSV files a run appends to after every episode.
TABLES = {"metrics.csv": METRIC_COLUMNS, "discoveries.csv": DISCOVERY_COLUMNS, "baselines.csv": BASELINE_COLUMNS}
_NO_ANSWER = (AnswerStatus.TIMEOUT, AnswerStatus.ERROR)
#: Builds the robots of a run driven elsewhere (config, campus, pool, run name, robot names).
RobotsFactory = Callable[[RunConfig, Campus, OperatorPool, str, list[str]], Robots]
#: Re-exported: the rows and starts of the loop.
__all__ = ["EpisodeStart", "EpisodeTotals", "baseline_row", "metrics_row", "run"]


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
        "timeouts": totals.timeouts,
        "outage_steps": totals.outage_steps,
    }


def _office_letter(campus: Campus, cell: Sequence[int]) -> str:
    for letter, at in campus.offices.items():
        if at == (int(cell[0]), int(cell[1])):
            return letter
    raise ConfigError(f"{campus.source}: cell {tuple(cell)} is not an office")


@dataclass(slots=True)
class _State:
    """Everything a run carries from one episode to the next (what a resume point holds)."""

    env: CampusDeliveryEnv
    agents: dict[str, CASAgent]
    visited: dict[str, set[int]]
    engines: Engines = (None, {})
    published: int = 0
    authority: dict[str, object] | None = None
    first: bool = True
    fleet: FleetBeliefs | None = None


def _resume(config: RunConfig, out: Path | None, existing: str, live: dict[str, object]) -> tuple[int, _State | None]:
    """Prepare the output folder; for a resumed run, load its point and drop what came after it.

    Returns:
        (the last finished episode or -1, the state after it or None).
    """
    if out is None or not prepare_out(out, existing, keep=(config.credentials,)):
        return -1, None
    stored = stored_config(out)
    check_resumable(config, stored, 0, out / "config.json")
    point = load_point(out / RESUME_FILE, live)
    if not isinstance(point.state, _State):
        raise ConfigError(f"{out / RESUME_FILE}: not the resume point of a run")
    check_resumable(config, stored, point.episode + 1, out / "config.json")
    with FeedbackStore(out / "feedback.sqlite") as store:
        dropped = store.rollback_from((point.episode + 1) * config.trials)
    log.info("resuming %s after episode %d (%d records of later episodes dropped)", out, point.episode, dropped)
    return point.episode, point.state


def run(
    config: RunConfig,
    *,
    progress: bool = True,
    name: str = "",
    stop: StopRequest | None = None,
    existing: str = "refuse",
    robots_factory: RobotsFactory | None = None,
) -> RunResult:
    """Run ``config`` end to end, writing its output folder (if ``config.out``) as episodes finish.

    Seeds: the root seed is split (``SeedSequence.spawn``) into the env's stream, one stream kept for
    compatibility of the split, the discovery engines' stream and one stream per robot. The fleet-wide
    profiles (``competence="shared"``) are seeded as the first robot's own would be: a fleet of one
    robot learns as a lone robot does until its first feature update (the fleet then fits a fresh profile
    for the new features, where a lone robot refits its own).
    The operators' answers are keyed on (seed, operator, robot, episode, step) with the run's own seed, so that
    operators served by another process (``multicas operators --seed S``) answer exactly alike.

    Args:
        config: the run.
        progress: draw a progress bar on stderr.
        name: the run id in every key (default ``config.run_id`` or ``<campus>-s<seed>``).
        stop: checked between env steps; once set, the run stops with RunInterrupted.
        existing: what to do with a non-empty output folder: "refuse", "resume" (continue the run in
            it, with the same settings; ``episodes`` may grow) or "overwrite".
        robots_factory: builds the robots when they live elsewhere (``multicas world``: agent processes);
            default: the agents in this process. Such a run keeps no resume point.

    Raises:
        ConfigError: for bad input (campus, pool, flags, output folder), before anything is written.
        RunInterrupted: ``stop`` was set. OperatorOutage: operators went away for good.
        TransportError: records or steps failed. In every case the finished episodes are written.
    """
    started = time.perf_counter()
    campus = load_campus(config.campus)
    pool = load_pool(config.pool, campus)
    check_pool_for_run(pool, config.robots)
    check_campus_for_run(campus)
    tasks = config.fixed_tasks(campus)
    settings = agent_settings(config)
    run_name = name or config.run_id or f"{campus.name}-s{config.seed}"
    root = np.random.SeedSequence(config.seed)
    env_seq, _unused, discovery_seq, *_agent_seqs = root.spawn(3 + config.robots)
    env_seed = int(env_seq.generate_state(1)[0] & 0x7FFFFFFF)
    out = Path(config.out) if config.out else None
    if robots_factory is not None and existing == "resume":
        raise ConfigError("--resume is not supported when the robots run in agent processes")
    guard = OutageGuard(pool)
    live: dict[str, object] = {"campus": campus, "authority": guard}
    done, saved = _resume(config, out, existing, live)
    wiring = Wiring(
        config,
        campus,
        pool,
        run_name,
        config.seed,
        discovery_seq,
        resumed=None if saved is None else saved.engines,
        published=0 if saved is None else saved.published,
    )
    result = RunResult(config=config, episodes_done=done + 1)
    files: RunFiles | None = None
    robots: Robots | None = None
    try:
        guard.attach(wiring.authority)
        if saved is None:
            env = parallel_env(
                campus=campus,
                n_robots=config.robots,
                max_cycles=config.max_cycles,
                tasks=tasks,
                authority=guard,
                run=run_name,
                costs=settings.costs,
            )
            names = list(env.possible_agents)
            if robots_factory is not None:
                robots = robots_factory(config, campus, pool, run_name, names)
                state = _State(env, {}, {})
            else:
                local = build_local(config, campus, pool, run_name, names)
                robots = local
                state = _State(env, local.agents, local.visited, fleet=local.fleet)
        else:
            state = saved
            if state.authority is not None:
                wiring.authority.restore(state.authority)
            robots = LocalRobots(state.agents, state.visited, Evaluator(campus, pool, settings.costs), state.fleet)
        tables = {
            "metrics.csv": result.metrics,
            "discoveries.csv": result.discoveries,
            "baselines.csv": result.baselines,
        }
        if out is not None:
            files = RunFiles(out, TABLES, keep_through=None if saved is None else done)
            for table, rows in tables.items():
                rows.extend(files.kept[table])
            result.status = "running"
            write_config(out, config_body(result, campus, pool))
        keep = out is not None and robots_factory is None
        writer = ResumeWriter(out / RESUME_FILE, live, config.episodes - 1) if keep and out is not None else None
        bar = Progress(config.episodes, enabled=progress)
        for episode in range(result.episodes_done, config.episodes):
            if stop is not None:
                stop.check()
            produced = _episode(config, episode, state, robots, wiring, guard, env_seed, campus, stop)
            for (table, rows), new in zip(tables.items(), produced, strict=True):
                rows.extend(new)
                if files is not None:
                    files.append(table, new)
            result.episodes_done = episode + 1
            if writer is not None and writer.due(episode):
                state.engines, state.published = wiring.engines, wiring.published
                state.authority = wiring.authority.snapshot()
                writer.write(ResumePoint(episode, state))
            metrics = produced[0]
            mean_regret = float(np.nanmean(np.array([m["policy_regret"] for m in metrics], dtype=float)))
            mean_lo = float(np.nanmean(np.array([m["level_optimality_obstacle"] for m in metrics], dtype=float)))
            bar.update(episode + 1, f"regret {mean_regret:.3f} LO obstacle {mean_lo:.3f}")
        result.status = "complete"
        return result
    except BaseException as err:
        result.status = f"{type(err).__name__}: {err}"
        raise
    finally:
        result.operators = wiring.authority.stats()
        result.wall_s = time.perf_counter() - started
        if robots is not None:
            robots.close()
            result.world = robots.report()
        wiring.close()
        result.records = _run_records(out, wiring.records, resumed=saved is not None)
        result.consistency, result.pool_alpha = operator_consistency(
            campus, result.records, config.operator_model == "mixture"
        )
        if out is not None and files is not None:
            result.out = out
            try:
                write_summary(result, campus, pool, out)
            except Exception:  # the summary must not hide how the run ended
                log.exception("writing the summary of %s failed", out)


def _run_records(out: Path | None, published: list[FeedbackRecord], *, resumed: bool) -> list[FeedbackRecord]:
    """Every record of the run: those published by this process, or for a resumed run the store's."""
    if not resumed or out is None:
        return list(published)
    with FeedbackStore(out / "feedback.sqlite") as store:
        return store.records()


def _episode(
    config: RunConfig,
    episode: int,
    state: _State,
    robots: Robots,
    wiring: Wiring,
    guard: OutageGuard,
    env_seed: int,
    campus: Campus,
    stop: StopRequest | None,
) -> tuple[list[MetricsRow], list[MetricsRow], list[MetricsRow]]:
    """Run one episode (its trials); returns its metrics, discoveries and baselines rows."""
    env = state.env
    names = list(env.possible_agents)
    episode_tasks: dict[str, tuple[str, str]] | None = None
    totals = {a: EpisodeTotals() for a in names}
    begin: dict[str, EpisodeStart] = {}
    baselines: list[MetricsRow] = []
    checkpoint = config.checkpoint_every > 0 and (
        episode % config.checkpoint_every == 0 or episode == config.episodes - 1
    )
    for trial in range(config.trials):
        number = episode * config.trials + trial
        options: dict[str, object] = {"episode": number}
        if episode_tasks is not None:
            options["tasks"] = list(episode_tasks.values())
        _, infos = env.reset(seed=env_seed if state.first else None, options=options)
        state.first = False
        if episode_tasks is None:
            episode_tasks = {
                a: (_office_letter(campus, infos[a]["start"]), _office_letter(campus, infos[a]["goal"])) for a in names
            }
        starts, rows = robots.begin(number, episode, trial, {a: infos[a] for a in names}, episode_tasks, checkpoint)
        begin.update(starts)
        baselines.extend(rows)
        while env.agents:
            if stop is not None:
                stop.check()
            actions = robots.act(list(env.agents))
            _, rewards, _, _, step_infos = env.step(actions)
            outage = guard.outage()
            for a in actions:
                totals[a].timeouts += step_infos[a]["status"] in _NO_ANSWER
                totals[a].outage_steps += outage
            for record in robots.observe(actions, step_infos, rewards):
                wiring.publish(record)
        for record in robots.end_trial():
            wiring.publish(record)
        for a in names:
            totals[a].add(robots.stats(a))
    # The step is asked for first: a discovery service of its own process runs it while the robots refit
    # (the records it reads are all published; the robots' refit reads none of its result).
    asked = wiring.ask_discovery(episode)
    robots.end_episode()
    discoveries = wiring.discover(episode, robots.takers(), asked)
    metrics = [metrics_row(episode, a, begin[a], totals[a], config.trials, robots.signals_total(a)) for a in names]
    return metrics, discoveries, baselines
