"""The ``multicas`` command: ``run`` (the main job), ``study NAME`` and the distributed pieces.

Bad input (an unknown flag, a broken campus or pool file, an output folder that holds a run) prints ONE
line ``multicas: error: ...`` on stderr and exits with code 2, without a traceback. A run that fails
(its operators went away, its records were not stored) prints one line and exits 1; SIGINT / SIGTERM
stop a run after writing the outputs of its finished episodes, with one line and exit 130 / 143.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from multicas.errors import ConfigError, MulticasError, RunInterrupted, TransportError
from multicas.transport.process import LOG_LEVELS, OneLineParser, bounded_int, configure_logging

if TYPE_CHECKING:
    from multicas.runtime import RunConfig

EXIT_USAGE = 2
#: A run that failed (operators gone, records not acknowledged, a service gave up).
EXIT_FAILURE = 1


def _add_run_arguments(p: argparse.ArgumentParser, *, world: bool = False) -> None:
    """The run's flags. Only the flags given land in the namespace (the others are SUPPRESSed), so that
    ``--resume`` can take the rest from the run's ``config.json``."""
    from multicas.exploration import EXPLORE_MODES
    from multicas.fleet import COMPETENCE_MODES
    from multicas.operator_models import OPERATOR_MODELS
    from multicas.profiles import PROFILES
    from multicas.runtime import DISCOVERY_ALIASES, DISCOVERY_MODES, LEARNERS, TRANSPORTS, RunConfig
    from multicas.runtime.config import LIMITS

    d = RunConfig()

    def count(name: str) -> Callable[[str], int]:
        return bounded_int(*LIMITS[name])

    def add(flag: str, help_text: str, **kwargs: Any) -> None:
        name = flag[2:].replace("-", "_")
        default = getattr(d, name, None)
        shown = f" (default {default})" if default not in (None, "", False) else ""
        p.add_argument(flag, default=argparse.SUPPRESS, help=help_text + shown, **kwargs)

    add("--campus", "small, large, reference, or a campus TOML file")
    add("--pool", "paper, default, or an operator pool TOML file")
    add("--robots", "number of robots", type=count("robots"))
    add("--episodes", "number of episodes", type=count("episodes"))
    add("--seed", "root seed", type=count("seed"))
    add(
        "--discovery",
        "feature discovery: shared service (alias on), per robot, or off",
        choices=(*DISCOVERY_MODES, *DISCOVERY_ALIASES),
    )
    add("--profile", "feedback profile", choices=PROFILES)
    add(
        "--operator-model",
        "who answered: pooled (ignored), per-operator (partially pooled) or mixture (latent operator types), "
        "in the profiles and in discovery",
        choices=OPERATOR_MODELS,
    )
    add(
        "--competence",
        "who each robot learns lambda from: its own records (per-robot) or every robot's (shared, one "
        "fleet-wide profile; each robot keeps its own kappa and plan)",
        choices=COMPETENCE_MODES,
    )
    add(
        "--ga2m-search",
        "each GA2M profile grid-searches its EBM hyperparameters once, at 200 rows (the paper's procedure)",
        action="store_true",
    )
    add("--transport", "zenoh = real sessions on 127.0.0.1; memory = in process", choices=TRANSPORTS)
    add(
        "--explore",
        "keep asking where answers are scarce: directed (optimistic, and ask at a scarce obstacle the plan "
        "would pass by), optimistic, credible-bound gates only, or off (the paper's point estimates)",
        choices=EXPLORE_MODES,
    )
    add("--learner", "cas learns; level0, initial and oracle are the never-learning baselines", choices=LEARNERS)
    add(
        "--checkpoint-every",
        "every N episodes also score the mean regret over every task; 0 = never",
        type=count("checkpoint_every"),
    )
    add("--task", "a fixed task (office letters), default random", metavar="START:GOAL")
    add("--max-cycles", "steps per episode", type=count("max_cycles"))
    add("--trials", "executions of each episode's plan", type=count("trials"))
    add("--out", "output folder (default runs/<campus>-r<robots>-s<seed>-<time>); one run per folder")
    add(
        "--operators-at",
        "use the operators a `multicas operators --listen` process serves there (zenoh only)",
        metavar="tcp/127.0.0.1:PORT",
    )
    add(
        "--discovery-at",
        "use the discovery service a `multicas discovery` process serves there (zenoh, shared discovery)",
        metavar="tcp/127.0.0.1:PORT",
    )
    add("--run-id", "run id in the Zenoh keys (match the operators' --run)")
    add(
        "--credentials",
        "credentials file (multicas credentials) for authentication and access control; default: fresh "
        "ones in the run folder",
        metavar="FILE",
    )
    add("--insecure", "no authentication, no access control (debugging only)", action="store_true")
    existing = p.add_mutually_exclusive_group()
    existing.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last resume point (its settings; --episodes may grow)",
    )
    existing.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    if world:
        _add_world_arguments(p)
        return
    p.add_argument(
        "--processes",
        action="store_true",
        help="run the default topology as processes: a router, the operators, the discovery service and the "
        "run, each authenticated (see multicas launch)",
    )


def _add_world_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``multicas world`` beyond the run's."""
    from multicas.runtime.world import STEP_DEADLINE_S

    p.add_argument(
        "--agents-at",
        required=True,
        metavar="tcp/127.0.0.1:PORT",
        help="the router the agent processes (multicas agent) connect to",
    )
    p.add_argument(
        "--step-deadline",
        type=float,
        default=STEP_DEADLINE_S,
        help="seconds a step waits for the robots' actions; a robot whose action is missing waits that step "
        "(default %(default)s)",
    )
    p.add_argument(
        "--join-timeout",
        type=float,
        default=60.0,
        help="seconds to wait for agent processes to offer every robot (default %(default)s)",
    )
    p.add_argument(
        "--start-deadline",
        type=float,
        default=300.0,
        help="seconds a reset waits for the robots' starts (planning, scoring, refits; default %(default)s)",
    )


def _run_config(args: argparse.Namespace) -> RunConfig:
    from dataclasses import asdict, fields

    from multicas.runtime import RunConfig
    from multicas.runtime.folder import stored_config

    names = {f.name for f in fields(RunConfig)}
    given = {k: v for k, v in vars(args).items() if k in names}
    if args.resume:
        if "out" not in given:
            raise ConfigError("--resume needs --out DIR (the folder of the run to continue)")
        return RunConfig(**{**asdict(stored_config(Path(given["out"]))), **given})
    if "out" not in given:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        campus, robots, seed = (given.get(k, getattr(RunConfig(), k)) for k in ("campus", "robots", "seed"))
        given["out"] = str(Path("runs") / f"{Path(str(campus)).stem}-r{robots}-s{seed}-{stamp}")
    return RunConfig(**given)


def _run(args: argparse.Namespace) -> int:
    from multicas.report import baseline_summary, format_tables, robot_summary
    from multicas.runtime import run
    from multicas.runtime.signals import stop_on_signals

    config = _run_config(args)
    existing = "resume" if args.resume else "overwrite" if args.overwrite else "refuse"
    runner: Callable[..., Any] = run
    if args.command == "world":
        from multicas.runtime.world import WorldSettings, run_world

        settings = WorldSettings(
            agents_at=args.agents_at,
            step_deadline_s=args.step_deadline,
            join_timeout_s=args.join_timeout,
            start_deadline_s=args.start_deadline,
        )

        def runner(config: RunConfig, **kwargs: Any) -> Any:
            return run_world(config, settings, **kwargs)

    elif args.processes:
        from multicas.runtime.launch import default_topology, launch

        if existing != "refuse" or config.operators_at or config.discovery_at or config.transport != "zenoh":
            raise ConfigError("--processes starts every piece itself: no --resume, --overwrite, --*-at or --transport")
        return launch(default_topology(config))
    try:
        with stop_on_signals() as stop:
            result = runner(config, progress=not args.quiet, stop=stop, existing=existing)
    except RunInterrupted as err:
        done = _episodes_done(config.out)
        sys.stderr.write(
            f"multicas: {err} after {done} of {config.episodes} episodes; their outputs are in {config.out} "
            "(continue with --resume)\n"
        )
        return 128 + err.signum
    except TransportError as err:
        done = _episodes_done(config.out)
        sys.stderr.write(f"multicas: error: {err} (after {done} episodes, whose outputs are in {config.out})\n")
        return EXIT_FAILURE
    robots = robot_summary(result.metrics, result.discoveries)
    print(format_tables(robots, result.operators, baseline_summary(result.baselines)))
    print(f"\nwrote {result.out} in {result.wall_s:.1f} s")
    return 0


def _episodes_done(out: str) -> int:
    import json

    try:
        return int(json.loads((Path(out) / "config.json").read_text(encoding="utf-8"))["episodes_done"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _study(args: argparse.Namespace, rest: Sequence[str]) -> int:
    import importlib

    module_name = args.name.replace("-", "_")
    try:
        module = importlib.import_module(f"studies.{module_name}")
    except ModuleNotFoundError as err:
        if err.name != f"studies.{module_name}":
            raise
        from studies import available

        raise MulticasError(f"unknown study {args.name!r} (available: {', '.join(available())})") from err
    main: Callable[[Sequence[str]], int] = module.main
    return main(list(rest))


def _delegate(target: str) -> Callable[[Sequence[str]], int]:
    def call(argv: Sequence[str]) -> int:
        import importlib

        module_name, func = target.split(":")
        return int(getattr(importlib.import_module(module_name), func)(list(argv)))

    return call


#: Sub-commands implemented elsewhere, each a ``main(argv) -> int``.
DELEGATED: dict[str, tuple[str, str]] = {
    "operators": ("operators.service:main", "serve a pool of simulated operators over Zenoh"),
    "router": ("multicas.transport.router:router_main", "run a Zenoh router on 127.0.0.1"),
    "discovery": ("multicas.discovery.cli:main", "run the shared discovery service over Zenoh"),
    "credentials": ("multicas.transport.credentials:credentials_main", "make a run's credentials file (0600)"),
    "launch": ("multicas.runtime.launch:launch_main", "start and supervise a topology of processes (TOML)"),
    "agent": ("multicas.runtime.agent_process:agent_main", "robots' CAS agents as a process, driven by multicas world"),
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``multicas`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = OneLineParser(prog="multicas", description="Competence-aware robots that learn when to ask a human.")
    parser.add_argument(
        "--log-level",
        type=str.upper,
        choices=LOG_LEVELS,
        default="WARNING",
        help="what multicas logs on stderr (default %(default)s)",
    )
    sub = parser.add_subparsers(dest="command", parser_class=OneLineParser)
    run_parser = sub.add_parser("run", help="the main job: robots, operators and discovery on a campus")
    _add_run_arguments(run_parser)
    world_parser = sub.add_parser("world", help="the campus stepping a run whose robots are agent processes")
    _add_run_arguments(world_parser, world=True)
    study_parser = sub.add_parser("study", help="run a study (multicas study NAME --help)")
    study_parser.add_argument("name", help="study name, e.g. reproduce-seed")
    for name, (_, help_text) in DELEGATED.items():
        sub.add_parser(name, help=help_text, add_help=False)

    if argv and argv[0] in DELEGATED:
        configure_logging("INFO", zenoh_errors=False)
        try:
            return _delegate(DELEGATED[argv[0]][0])(argv[1:])
        except MulticasError as err:
            sys.stderr.write(f"multicas {argv[0]}: error: {err}\n")
            return EXIT_USAGE
    if not argv:
        argv = ["run"]
    if argv[0] == "study" and len(argv) > 1 and not argv[1].startswith("-"):
        # Everything after the study's name is the study's own (``multicas study NAME --help`` included).
        configure_logging("WARNING", zenoh_errors=False)
        try:
            return _study(argparse.Namespace(name=argv[1]), argv[2:])
        except MulticasError as err:
            sys.stderr.write(f"multicas: error: {err}\n")
            return EXIT_USAGE
    args = parser.parse_args(argv)
    configure_logging(args.log_level, zenoh_errors=False)
    try:
        if args.command == "study":
            return _study(args, [])
        return _run(args)
    except MulticasError as err:
        sys.stderr.write(f"multicas: error: {err}\n")
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
