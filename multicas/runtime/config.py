"""A run's configuration: every choice a user makes, validated before anything starts."""

from __future__ import annotations

from dataclasses import dataclass

from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.exploration import EXPLORE_MODES
from multicas.fleet import COMPETENCE_MODES
from multicas.operator_models import DEFAULT_OPERATOR_MODEL, OPERATOR_MODELS
from multicas.profiles import PROFILES
from multicas.transport.config import parse_endpoint
from multicas.validation import validate_id

DISCOVERY_MODES: tuple[str, ...] = ("off", "shared", "per-robot")
#: Other accepted spellings of a discovery mode: ``on`` is the shared service.
DISCOVERY_ALIASES: dict[str, str] = {"on": "shared"}
TRANSPORTS: tuple[str, ...] = ("memory", "zenoh")
#: Who the robots are: ``cas`` learns; the others never learn and are the baselines every learning result
#: is shown next to: ``level0`` hands every obstacle to the human, ``initial`` keeps the initial kappa and
#: the uniform prior, ``oracle`` plans with the operators' true feedback on the complete model (chi).
LEARNERS: tuple[str, ...] = ("cas", "level0", "initial", "oracle")
#: The ranges of the integer settings (inclusive): beyond them a run would not fit in memory or time,
#: or its counters would leave the range every message and the store accept.
LIMITS: dict[str, tuple[int, int]] = {
    "robots": (1, 64),
    "episodes": (1, 100_000),
    "seed": (0, 2**63 - 1),
    "max_cycles": (1, 100_000),
    "trials": (1, 100),
    "checkpoint_every": (0, 100_000),
}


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
        learner: ``cas`` or a never-learning baseline (:data:`LEARNERS`); baselines need ``discovery="off"``.
        checkpoint_every: every this many episodes (and at the last) also score every robot's mean regret
            over every task (``policy_regret_tasks``); 0 = never (it costs one plan per office and robot).
        explore: how robots keep asking where answers are scarce (:data:`multicas.exploration.EXPLORE_MODES`;
            ``directed`` by default, ``off`` is the paper's behaviour).
        operator_model: who answered, in the profiles and in discovery (:mod:`multicas.operator_models`):
            ``pooled`` (ignored), ``per-operator`` or ``mixture`` (latent operator types).
        discovery_at: with transport "zenoh" and shared discovery, use the discovery service a ``multicas
            discovery`` process serves there (started with the run's --run, --seed, --campus, --profile and
            --operator-model, so that it draws what the in-process service would) instead of one in process.
        credentials: with transport "zenoh", the run's credentials file (``multicas credentials``); "" =
            generate fresh ones in the run folder (``credentials``, mode 0600). Needed with ``operators_at``.
        insecure: with transport "zenoh", no authentication and no access control (debugging only).
        competence: ``per-robot`` (each robot learns lambda from its own records) or ``shared`` (one
            fleet-wide lambda from every robot's records, :mod:`multicas.fleet`); independent of ``discovery``.
        ga2m_search: each GA2M profile grid-searches its EBM hyperparameters once, when its data first reach
            200 rows (the paper's procedure; :class:`multicas.ga2m_settings.GA2MSettings`). Off by default: on
            the default run it was half of what the GA2M costs over counts, and it changed no outcome (8
            seeds) and no held-out log-loss (``benchmarks/learning.py``); ``reproduce-seed`` turns it on.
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
    explore: str = "directed"
    checkpoint_every: int = 0
    learner: str = "cas"
    operator_model: str = DEFAULT_OPERATOR_MODEL
    discovery_at: str = ""
    credentials: str = ""
    insecure: bool = False
    competence: str = "shared"
    ga2m_search: bool = False

    def __post_init__(self) -> None:
        for name, (low, high) in LIMITS.items():
            value, flag = getattr(self, name), "--" + name.replace("_", "-")
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(f"{flag} must be an integer, got {value!r}")
            if not low <= value <= high:
                bound = f">= {low}" if value < low else f"<= {high}"
                raise ConfigError(f"{flag} must be {bound}, got {value}")
        for name in (
            "campus",
            "pool",
            "discovery",
            "profile",
            "transport",
            "task",
            "out",
            "operators_at",
            "run_id",
            "credentials",
            "competence",
        ):
            if not isinstance(getattr(self, name), str):
                raise ConfigError(f"--{name.replace('_', '-')} must be a string, got {getattr(self, name)!r}")
        object.__setattr__(self, "discovery", DISCOVERY_ALIASES.get(self.discovery, self.discovery))
        choices = (
            ("discovery", DISCOVERY_MODES),
            ("profile", PROFILES),
            ("transport", TRANSPORTS),
            ("explore", EXPLORE_MODES),
            ("learner", LEARNERS),
            ("operator_model", OPERATOR_MODELS),
            ("competence", COMPETENCE_MODES),
        )
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                flag = name.replace("_", "-")
                raise ConfigError(f"--{flag} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if self.learner != "cas" and self.discovery != "off":
            raise ConfigError(f"--learner {self.learner} never learns: it needs --discovery off")
        if self.operators_at and self.transport != "zenoh":
            raise ConfigError("--operators-at needs --transport zenoh")
        if self.operators_at:
            parse_endpoint(self.operators_at, listen=False)
        for name in ("insecure", "ga2m_search"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"--{name.replace('_', '-')} must be true or false, got {getattr(self, name)!r}")
        if (self.credentials or self.insecure) and self.transport != "zenoh":
            raise ConfigError("--credentials and --insecure need --transport zenoh")
        if self.credentials and self.insecure:
            raise ConfigError("give either --credentials FILE or --insecure, not both")
        if self.discovery_at:
            parse_endpoint(self.discovery_at, listen=False)
            if self.transport != "zenoh" or self.discovery != "shared":
                raise ConfigError("--discovery-at needs --transport zenoh and --discovery shared")
        for name in ("operators_at", "discovery_at"):
            if getattr(self, name) and not (self.credentials or self.insecure):
                flag = "--" + name.replace("_", "-")
                raise ConfigError(
                    f"{flag} needs --credentials FILE (the file its services were started with) or --insecure"
                )
        if self.run_id:
            validate_id(self.run_id, "run")
        if self.task and (self.task.count(":") != 1 or not all(self.task.split(":"))):
            raise ConfigError(f"--task must look like START:GOAL (two office letters), got {self.task!r}")

    def fixed_tasks(self, campus: Campus) -> list[tuple[str, str]] | None:
        """The ``task`` as one (start, goal) office pair per robot, checked against ``campus``; None if random.

        Raises:
            ConfigError: an office the campus does not have, or the same office twice.
        """
        if not self.task:
            return None
        start, goal = self.task.split(":")
        for letter in (start, goal):
            if letter not in campus.offices:
                raise ConfigError(
                    f"--task: {campus.source} has no office {letter!r} (offices: {''.join(campus.offices)})"
                )
        if start == goal:
            raise ConfigError("--task: start and goal must differ")
        return [(start, goal)] * self.robots
