"""The runtime: wires the PettingZoo campus, the CAS agents, the operators and discovery into a run.

This module (with :mod:`multicas.cli`) is the only part of :mod:`multicas` that may import
:mod:`envs` and :mod:`operators`; the truth it takes from :mod:`operators.truth` goes to the metrics only.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from multicas.agent import AgentSettings, CASAgent, format_features
from multicas.campus import Campus, load_campus
from multicas.competence import level_optimality, obstacle_level_optimality
from multicas.domain import DomainModel, build_domain, normalise_features
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord
from multicas.messages import FeatureUpdate

if TYPE_CHECKING:
    from multicas.autonomy import CostModel
    from operators.authority import PoolAuthority
    from operators.pool import OperatorPool

log = logging.getLogger(__name__)

DISCOVERY_MODES = ("off", "shared", "per-robot")
#: Accepted spellings of a discovery mode (issue 3 introduced ``--discovery on``; it is the shared service).
DISCOVERY_ALIASES = {"on": "shared"}
PROFILES = ("counts", "ga2m")
TRANSPORTS = ("memory", "zenoh")

#: The metrics columns every run writes (later issues only append columns).
METRIC_COLUMNS = (
    "episode",
    "robot",
    "level_optimality_all",
    "level_optimality_visited",
    "expected_cost",
    "incurred_cost",
    "signals",
    "signals_cumulative",
    "active_features",
    "operator_wait_steps",
    "level_optimality_obstacle_action",
    "steps",
    "reached_goal",
    "start",
    "goal",
)
DISCOVERY_COLUMNS = ("episode", "robot", "obstacle", "features", "score", "gain", "accuracy_current", "accuracy_new")


@dataclass(frozen=True, slots=True, kw_only=True)
class RunConfig:
    """Everything a run needs; written to ``config.json``.

    Attributes:
        campus: built-in campus name or path.
        pool: built-in pool name or path.
        robots: number of robots.
        episodes: number of episodes.
        seed: root seed (every stream is split from it).
        discovery: "off", "shared" (alias "on") or "per-robot".
        profile: feedback profile kind, "counts" or "ga2m".
        transport: "memory" (in process) or "zenoh" (real sessions on loopback).
        task: a fixed "START:GOAL" office pair for every robot, or "" for random tasks.
        max_cycles: env steps per episode before truncation.
        out: output folder ("" = do not write files).
        trials: times each episode's plan is executed (pyCAS used 10 for cost averages); learning uses all.
        operators_at: with transport "zenoh", use the operators served at this endpoint (``multicas
            operators --listen ...`` in another process) instead of serving the pool in process.
        run_id: the run id in every Zenoh key (must match the external operators' ``--run``); default
            ``<campus>-s<seed>``.
    """

    campus: str = "large"
    pool: str = "default"
    robots: int = 4
    episodes: int = 60
    seed: int = 0
    discovery: str = "shared"
    profile: str = "ga2m"
    transport: str = "zenoh"
    task: str = ""
    max_cycles: int = 500
    out: str = ""
    trials: int = 1
    operators_at: str = ""
    run_id: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "discovery", DISCOVERY_ALIASES.get(self.discovery, self.discovery))
        if self.robots < 1:
            raise ConfigError(f"--robots must be >= 1, got {self.robots}")
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}")
        if self.trials < 1:
            raise ConfigError(f"--trials must be >= 1, got {self.trials}")
        if self.max_cycles < 1:
            raise ConfigError(f"--max-cycles must be >= 1, got {self.max_cycles}")
        for name, allowed in (("discovery", DISCOVERY_MODES), ("profile", PROFILES), ("transport", TRANSPORTS)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"--{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if self.operators_at and self.transport != "zenoh":
            raise ConfigError("--operators-at needs --transport zenoh")
        if self.task and (self.task.count(":") != 1 or not all(self.task.split(":"))):
            raise ConfigError(f"--task must look like START:GOAL (two office letters), got {self.task!r}")


@dataclass(slots=True)
class RunResult:
    """What a run produced (also written to files when ``out`` is set)."""

    config: RunConfig
    metrics: list[dict[str, object]] = field(default_factory=list)
    discoveries: list[dict[str, object]] = field(default_factory=list)
    operators: dict[str, dict[str, float]] = field(default_factory=dict)
    wall_s: float = 0.0
    out: Path | None = None


def make_profile_factory(kind: str, seed: int, *, search: bool = False) -> Callable[[], FeedbackProfile]:
    """A factory of fresh feedback profiles of ``kind`` ("counts" or "ga2m").

    With ``search`` each GA2M profile selects its hyperparameters once (a cross-validated grid search, as
    the paper did) when its data first reach the search threshold, and keeps them for every later refit;
    the robots' long-lived profiles use it. Discovery fits a fresh profile per candidate and pass, so it
    compares candidates under the fast default hyperparameters instead (the same for every candidate).
    """
    if kind == "counts":
        return CountsProfile
    from multicas.ga2m import GA2MProfile, GA2MSettings  # imported lazily: interpret takes a second to import

    settings = GA2MSettings(search=search)
    counter = iter(range(1_000_000))
    return lambda: GA2MProfile(settings=settings, seed=seed + next(counter))


class Progress:
    """A small text progress bar on stderr (no dependency for ten lines)."""

    def __init__(self, total: int, enabled: bool = True, width: int = 30) -> None:
        import sys

        self.total, self.width, self.enabled = total, width, enabled
        self.stream = sys.stderr
        self.tty = self.stream.isatty()
        self.start = time.perf_counter()
        self._last_pct = -1

    def update(self, done: int, note: str = "") -> None:
        """Redraw the bar (on a terminal) or print a line every 10% (in logs)."""
        if not self.enabled:
            return
        frac = done / self.total
        filled = int(frac * self.width)
        bar = "#" * filled + "." * (self.width - filled)
        line = f"[{bar}] {done}/{self.total} episodes {time.perf_counter() - self.start:5.1f}s {note}"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done == self.total else ""))
            self.stream.flush()
        elif int(frac * 10) > self._last_pct or done == self.total:
            self._last_pct = int(frac * 10)
            self.stream.write(line + "\n")
            self.stream.flush()


def _tasks(campus: Campus, config: RunConfig) -> list[tuple[str, str]] | None:
    if not config.task:
        return None
    start, goal = config.task.split(":")
    for letter in (start, goal):
        if letter not in campus.offices:
            raise ConfigError(f"--task: {campus.source} has no office {letter!r} (offices: {''.join(campus.offices)})")
    if start == goal:
        raise ConfigError("--task: start and goal must differ")
    return [(start, goal)] * config.robots


class _Evaluator:
    """Computes level-optimality from the operators' truth (runtime side of the honesty boundary)."""

    def __init__(self, campus: Campus, pool: OperatorPool, costs: CostModel) -> None:
        from operators.truth import TrueFeedback, complete_model

        self.complete = complete_model(campus)
        self.truth = TrueFeedback(pool, self.complete)
        self.costs = costs
        self._projections: dict[int, tuple[DomainModel, np.ndarray]] = {}

    def projection(self, domain: DomainModel) -> np.ndarray:
        cached = self._projections.get(id(domain))
        if cached is None or cached[0] is not domain:
            cached = (domain, domain.project(self.complete))
            self._projections[id(domain)] = cached
        return cached[1]

    def complete_state(self, pose: Sequence[object], globals_: dict[str, str]) -> int:
        row, col, heading, dyn = pose
        return self.complete.state_at(int(row), int(col), int(heading), str(dyn), globals_)  # type: ignore[arg-type]

    def level_optimality(self, agent: CASAgent, goal: tuple[int, int], visited: set[int]) -> tuple[float, float, float]:
        """All-states, visited-states and obstacle-action level-optimality of the agent's current plan."""
        truth = self.truth.competence(agent.index, goal, self.costs)
        if agent.current_plan is None:
            raise ConfigError(f"{agent.name}: level-optimality needs a plan (call begin_episode first)")
        proj = self.projection(agent.domain)
        lo_all = level_optimality(truth, proj, agent.current_plan)
        obstacle = set(truth.obstacle_states.tolist())
        seen = np.array(sorted(visited & obstacle), dtype=np.int64)
        lo_visited = level_optimality(truth, proj, agent.current_plan, seen) if seen.size else float("nan")
        actions = self.complete.obstacle_action[truth.obstacle_states]
        lo_action = obstacle_level_optimality(truth, proj, agent.current_plan, actions)
        return lo_all, lo_visited, lo_action


def _office_letter(campus: Campus, cell: Sequence[int]) -> str:
    for letter, at in campus.offices.items():
        if at == (int(cell[0]), int(cell[1])):
            return letter
    raise ConfigError(f"{campus.source}: cell {tuple(cell)} is not an office")


def run(config: RunConfig, *, progress: bool = True, name: str = "") -> RunResult:
    """Run ``config`` end to end and (if ``config.out``) write its output folder.

    Raises:
        ConfigError: for bad input (campus, pool, flags), before anything is written.
    """
    from envs import parallel_env
    from operators.pool import load_pool

    started = time.perf_counter()
    campus = load_campus(config.campus)
    pool = load_pool(config.pool, campus)
    tasks = _tasks(campus, config)
    settings = AgentSettings()
    run_name = name or config.run_id or f"{campus.name}-s{config.seed}"
    root = np.random.SeedSequence(config.seed)
    env_seq, authority_seq, discovery_seq, *agent_seqs = root.spawn(3 + config.robots)
    env_seed = int(env_seq.generate_state(1)[0] & 0x7FFFFFFF)
    # The operators' answers are keyed on (seed, operator, robot, episode, step): the run's own seed, so
    # that operators served by another process (`multicas operators --seed S`) answer exactly alike.
    del authority_seq
    answer_seed = config.seed

    wiring = _Wiring.create(config, campus, pool, run_name, answer_seed, discovery_seq)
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
                    config.profile, int(agent_seqs[i].generate_state(1)[0] >> 1), search=True
                ),
            )
            for i, agent_name in enumerate(names)
        }
        evaluator = _Evaluator(campus, pool, settings.costs)
        visited: dict[str, set[int]] = {a: set() for a in names}
        result = RunResult(config=config)
        bar = Progress(config.episodes, enabled=progress)
        first = True
        for episode in range(config.episodes):
            episode_tasks: list[tuple[str, str]] | None = None
            totals = {a: {"incurred": 0.0, "signals": 0, "wait": 0, "steps": 0, "goal": 0} for a in names}
            begin: dict[str, dict[str, object]] = {}
            for trial in range(config.trials):
                options: dict[str, object] = {"episode": episode * config.trials + trial}
                if episode_tasks is not None:
                    options["tasks"] = episode_tasks
                _, infos = env.reset(seed=env_seed if first else None, options=options)
                first = False
                if episode_tasks is None:
                    episode_tasks = [
                        (_office_letter(campus, infos[a]["start"]), _office_letter(campus, infos[a]["goal"]))
                        for a in names
                    ]
                poses = {a: tuple(infos[a]["pose"]) for a in names}
                for a in names:
                    agent = agents[a]
                    agent.begin_episode(options["episode"], poses[a], tuple(infos[a]["goal"]), infos[a]["globals"])
                    visited[a].add(evaluator.complete_state(poses[a], infos[a]["globals"]))
                    if trial == 0:
                        lo_all, lo_visited, lo_action = evaluator.level_optimality(
                            agent, tuple(infos[a]["goal"]), visited[a]
                        )
                        begin[a] = {
                            "lo_all": lo_all,
                            "lo_visited": lo_visited,
                            "lo_action": lo_action,
                            "expected": agent.stats.expected_cost,
                            "features": format_features(agent.active),
                            "start": episode_tasks[names.index(a)][0],
                            "goal": episode_tasks[names.index(a)][1],
                        }
                while env.agents:
                    actions = {a: agents[a].act(poses[a]) for a in env.agents}
                    _, rewards, _, _, infos = env.step(actions)
                    for a in actions:
                        info = infos[a]
                        record = agents[a].observe(info, float(rewards[a]))
                        poses[a] = tuple(info["pose"])
                        visited[a].add(evaluator.complete_state(poses[a], info["globals"]))
                        if record is not None:
                            wiring.publish(record)
                for a in names:
                    stats = agents[a].stats
                    t = totals[a]
                    t["incurred"] += stats.incurred_cost
                    t["signals"] += stats.signals
                    t["wait"] += stats.wait_steps
                    t["steps"] += stats.steps
                    t["goal"] += int(stats.reached_goal)
            for a in names:
                agents[a].end_episode()
            result.discoveries.extend(wiring.discover(episode, agents))
            for a in names:
                b, t = begin[a], totals[a]
                result.metrics.append(
                    {
                        "episode": episode,
                        "robot": a,
                        "level_optimality_all": b["lo_all"],
                        "level_optimality_visited": b["lo_visited"],
                        "expected_cost": b["expected"],
                        "incurred_cost": t["incurred"] / config.trials,
                        "signals": t["signals"],
                        "signals_cumulative": agents[a].signals_total,
                        "active_features": b["features"],
                        "operator_wait_steps": t["wait"],
                        "level_optimality_obstacle_action": b["lo_action"],
                        "steps": t["steps"],
                        "reached_goal": t["goal"] / config.trials,
                        "start": b["start"],
                        "goal": b["goal"],
                    }
                )
            mean_lo = float(np.mean([float(begin[a]["lo_all"]) for a in names]))
            bar.update(episode + 1, f"LO {mean_lo:.3f}")
        result.operators = wiring.operator_stats()
        result.wall_s = time.perf_counter() - started
        if config.out:
            result.out = write_outputs(result, campus, wiring)
        return result
    finally:
        wiring.close()


class SharedDiscovery:
    """Algorithm 1 over pooled feedback: the logic of the shared discovery service (any transport)."""

    def __init__(
        self,
        campus: Campus,
        profile_factory: Callable[[], FeedbackProfile],
        rng: np.random.Generator,
        scope: str = "shared",
    ) -> None:
        from multicas.discovery import DiscoverySettings

        self.campus = campus
        self.log_ = FeedbackLog(campus)
        self.profile_factory = profile_factory
        self.rng = rng
        self.scope = scope
        # k = 3 as in the journal version: with k = 1 the single best-scored feature often cannot pass alpha
        # alone when the human's rule needs two of them (mechanism AND size); see the closing note.
        self.settings = DiscoverySettings(k=3)
        self.active = normalise_features(campus, campus.active)
        self.domain = build_domain(campus, self.active)
        self.version = 0
        self.results: list[tuple[int, object]] = []

    def on_step(self, episode: int, records: Sequence[FeedbackRecord]) -> FeatureUpdate | None:
        """Take in the records (idempotent), run one discovery pass, return an update if one was accepted."""
        from multicas.discovery import apply, discover

        # A canonical order (not arrival order), so that the seeded split is the same in memory and over Zenoh.
        self.log_.extend(sorted(records, key=lambda r: (r.episode, r.step, len(r.robot), r.robot)))
        result = discover(self.log_, self.domain, self.profile_factory, self.rng, self.settings)
        if not result.accepted:
            log.debug("discovery (%s) episode %d: nothing added: %s", self.scope, episode, result.reason)
            return None
        self.active = normalise_features(self.campus, apply(self.active, result, self.campus))
        self.domain = build_domain(self.campus, self.active)
        self.version += 1
        self.results.append((episode, result))
        log.info("discovery (%s) episode %d: added %s (gain %.3f)", self.scope, episode, result.features, result.gain)
        return FeatureUpdate(
            version=self.version, active=self.active, scope=self.scope, episode=episode, added=tuple(result.features)
        )


def _discovery_row(episode: int, robot: str, result: object) -> dict[str, object]:
    r = result  # a multicas.discovery.DiscoveryResult
    return {
        "episode": episode,
        "robot": robot,
        "obstacle": r.kind,
        "features": "+".join(r.features),  # type: ignore[attr-defined]
        "score": round(float(r.score), 6),
        "gain": round(float(r.gain), 6),  # type: ignore[attr-defined]
        "accuracy_current": round(float(r.accuracy_current), 6),  # type: ignore[attr-defined]
        "accuracy_new": round(float(r.accuracy_new), 6),  # type: ignore[attr-defined]
    }


class _Wiring:
    """How the pieces talk: in process ("memory") or over real Zenoh sessions on loopback ("zenoh")."""

    def __init__(
        self,
        config: RunConfig,
        campus: Campus,
        pool: OperatorPool,
        run_name: str,
        answer_seed: int,
        discovery_seq: np.random.SeedSequence,
    ) -> None:
        self.campus = campus
        self.pool = pool
        #: Every feedback record of the run, in publication order (written to feedback.sqlite).
        self.records: list[FeedbackRecord] = []
        #: The records published since the last discovery step.
        self.pending: list[FeedbackRecord] = []
        self._closers: list[Callable[[], None]] = []
        factory = make_profile_factory(config.profile, int(discovery_seq.generate_state(1)[0] >> 1))
        self.shared: SharedDiscovery | None = None
        self.per_robot: dict[str, SharedDiscovery] = {}
        if config.discovery == "shared":
            self.shared = SharedDiscovery(campus, factory, np.random.default_rng(discovery_seq))
        elif config.discovery == "per-robot":
            for i, child in enumerate(discovery_seq.spawn(config.robots)):
                name = f"robot_{i}"
                self.per_robot[name] = SharedDiscovery(campus, factory, np.random.default_rng(child), scope=name)
        self.authority = self._make_authority(answer_seed)

    @classmethod
    def create(
        cls,
        config: RunConfig,
        campus: Campus,
        pool: OperatorPool,
        run_name: str,
        answer_seed: int,
        discovery_seq: np.random.SeedSequence,
    ) -> _Wiring:
        """Build the wiring for ``config.transport``."""
        if config.transport == "zenoh":
            from multicas.runtime_zenoh import ZenohWiring

            return ZenohWiring(config, campus, pool, run_name, answer_seed, discovery_seq)
        return cls(config, campus, pool, run_name, answer_seed, discovery_seq)

    def _make_authority(self, answer_seed: int) -> PoolAuthority:
        from operators.authority import InProcessBackend, PoolAuthority

        return PoolAuthority(self.pool, seed=answer_seed, backend=InProcessBackend(self.pool, answer_seed))

    def publish(self, record: FeedbackRecord) -> None:
        """Hand one feedback record to discovery (and the durable store)."""
        self.pending.append(record)
        self.records.append(record)

    def _shared_step(self, episode: int, records: list[FeedbackRecord]) -> FeatureUpdate | None:
        if self.shared is None:
            raise ConfigError("a shared discovery step needs --discovery shared")
        return self.shared.on_step(episode, records)

    def discover(self, episode: int, agents: dict[str, CASAgent]) -> list[dict[str, object]]:
        """Run discovery after an episode and apply any feature update; returns discoveries.csv rows."""
        records, self.pending = self.pending, []
        rows: list[dict[str, object]] = []
        if self.shared is not None:
            update = self._shared_step(episode, records)
            if update is not None:
                for agent in agents.values():
                    agent.set_active_features(update.active, update.version)
                rows.append(_discovery_row(episode, "shared", self.shared.results[-1][1]))
        for name, service in self.per_robot.items():
            own = [r for r in records if r.robot == name]
            update = service.on_step(episode, own)
            if update is not None:
                agents[name].set_active_features(update.active, update.version)
                rows.append(_discovery_row(episode, name, service.results[-1][1]))
        return rows

    def save_records(self, path: Path) -> None:
        """Make ``path`` a durable SQLite copy of every feedback record of the run."""
        from multicas.store import FeedbackStore

        with FeedbackStore(path) as store:
            store.add_many(self.records)

    def operator_stats(self) -> dict[str, dict[str, float]]:
        """Per-operator statistics from the authority (requests answered, waits, ...)."""
        return dict(self.authority.stats())

    def close(self) -> None:
        """Close sessions and stores, newest first."""
        while self._closers:
            try:
                self._closers.pop()()
            except Exception:  # closing must go on even if one piece fails
                log.exception("error while closing the run's transport")


def write_outputs(result: RunResult, campus: Campus, wiring: _Wiring) -> Path:
    """Write config.json, metrics.csv, discoveries.csv, feedback.sqlite, summary.md and the plots."""
    from multicas import __version__
    from multicas.report import format_tables, plot_run, robot_summary, write_csv

    out = Path(result.config.out)
    out.mkdir(parents=True, exist_ok=True)
    config = {
        **asdict(result.config),
        "version": __version__,
        "campus_source": campus.source,
        "campus_name": campus.name,
        "operators": list(getattr(wiring.pool, "ids", ())),
        "assignment": getattr(wiring.pool, "assignment", ""),
        "wall_s": round(result.wall_s, 3),
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8")
    write_csv(out / "metrics.csv", METRIC_COLUMNS, result.metrics)
    write_csv(out / "discoveries.csv", DISCOVERY_COLUMNS, result.discoveries)
    wiring.save_records(out / "feedback.sqlite")
    plot_run(out / "metrics.csv", out / "discoveries.csv", out)
    robots = robot_summary(result.metrics, result.discoveries)
    table = format_tables(robots, result.operators)
    summary = [
        f"# multicas run: {campus.name}, {result.config.robots} robot(s), {result.config.episodes} episodes",
        "",
        f"seed {result.config.seed}, pool `{result.config.pool}` ({', '.join(config['operators'])}, "
        f"{config['assignment']}), discovery {result.config.discovery}, profile {result.config.profile}, "
        f"transport {result.config.transport}, {result.wall_s:.1f} s",
        "",
        "```",
        table,
        "```",
        "",
        "LO = level-optimality of the plan each robot starts an episode with, over all obstacle states",
        "(closed doors and crosswalks) and over the ones it has visited; cost err = mean |incurred - expected| /",
        "expected over the last 10 episodes. Plots: level_optimality.png, signals.png.",
    ]
    (out / "summary.md").write_text("\n".join(summary) + "\n", encoding="utf-8")
    return out


def discovery_main(argv: Sequence[str] | None = None) -> int:
    """``multicas discovery``: the shared discovery service as a process, running Algorithm 1 on its store.

    Takes ``--campus``, ``--profile`` and ``--seed`` for the algorithm; every other flag (``--store``, ``--run``,
    ``--listen`` / ``--connect`` ...) goes to :func:`multicas.discovery_service.main`.
    """
    import argparse

    from multicas import discovery_service

    parser = argparse.ArgumentParser(prog="multicas discovery", add_help=False)
    parser.add_argument("--campus", default="large")
    parser.add_argument("--profile", choices=PROFILES, default="ga2m")
    parser.add_argument("--seed", type=int, default=0)
    args, rest = parser.parse_known_args(list(argv or []))
    if "-h" in rest or "--help" in rest:
        print("multicas discovery [--campus NAME|FILE] [--profile counts|ga2m] [--seed S] + the options below\n")  # noqa: T201
        return discovery_service.main(rest)
    campus = load_campus(args.campus)
    root = np.random.SeedSequence(args.seed)
    _, _, discovery_seq, *_ = root.spawn(3)
    factory = make_profile_factory(args.profile, int(discovery_seq.generate_state(1)[0] >> 1))
    shared = SharedDiscovery(campus, factory, np.random.default_rng(discovery_seq))
    return discovery_service.main(rest, on_step=shared.on_step)
