"""The ``multicas`` command: ``run`` (the main job), ``study NAME`` and the distributed pieces.

Bad input (an unknown flag, a broken campus or pool file) prints ONE line ``multicas: error: ...`` on
stderr and exits with code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from multicas.errors import MulticasError
from multicas.transport.process import LOG_LEVELS, OneLineParser

EXIT_USAGE = 2


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    from multicas.exploration import EXPLORE_MODES
    from multicas.operator_models import OPERATOR_MODELS
    from multicas.profiles import PROFILES
    from multicas.runtime import DISCOVERY_ALIASES, DISCOVERY_MODES, LEARNERS, TRANSPORTS, RunConfig

    d = RunConfig()
    p.add_argument(
        "--campus", default=d.campus, help="small, large, reference, or a campus TOML file (default %(default)s)"
    )
    p.add_argument("--pool", default=d.pool, help="paper, default, or an operator pool TOML file (default %(default)s)")
    p.add_argument("--robots", type=int, default=d.robots, help="number of robots (default %(default)s)")
    p.add_argument("--episodes", type=int, default=d.episodes, help="number of episodes (default %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="root seed (default %(default)s)")
    p.add_argument(
        "--discovery",
        choices=(*DISCOVERY_MODES, *DISCOVERY_ALIASES),
        default=d.discovery,
        help="feature discovery: shared service (alias on), per robot, or off (default %(default)s)",
    )
    p.add_argument("--profile", choices=PROFILES, default=d.profile, help="feedback profile (default %(default)s)")
    p.add_argument(
        "--operator-model",
        choices=OPERATOR_MODELS,
        default=d.operator_model,
        help="who answered: pooled (ignored), per-operator (partially pooled) or mixture (latent operator types), "
        "in the profiles and in discovery (default %(default)s)",
    )
    p.add_argument(
        "--transport",
        choices=TRANSPORTS,
        default=d.transport,
        help="zenoh = real sessions on 127.0.0.1; memory = in process (default %(default)s)",
    )
    p.add_argument(
        "--explore",
        choices=EXPLORE_MODES,
        default=d.explore,
        help="keep asking where answers are scarce: optimistic, credible-bound gates only, or off "
        "(the paper's point estimates) (default %(default)s)",
    )
    p.add_argument(
        "--learner",
        choices=LEARNERS,
        default=d.learner,
        help="cas learns; level0, initial and oracle are the never-learning baselines (default %(default)s)",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=d.checkpoint_every,
        help="every N episodes also score the mean regret over every task; 0 = never (default %(default)s)",
    )
    p.add_argument("--task", default="", metavar="START:GOAL", help="a fixed task (office letters), default random")
    p.add_argument("--max-cycles", type=int, default=d.max_cycles, help="steps per episode (default %(default)s)")
    p.add_argument(
        "--trials", type=int, default=d.trials, help="executions of each episode's plan (default %(default)s)"
    )
    p.add_argument("--out", default="", help="output folder (default runs/<campus>-r<robots>-s<seed>-<time>)")
    p.add_argument(
        "--operators-at",
        default="",
        metavar="tcp/127.0.0.1:PORT",
        help="use the operators a `multicas operators --listen` process serves there (zenoh only)",
    )
    p.add_argument("--run-id", default="", help="run id in the Zenoh keys (match the operators' --run)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _run(args: argparse.Namespace) -> int:
    from multicas.report import baseline_summary, format_tables, robot_summary
    from multicas.runtime import RunConfig, run

    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or str(Path("runs") / f"{Path(args.campus).stem}-r{args.robots}-s{args.seed}-{stamp}")
    config = RunConfig(
        campus=args.campus,
        pool=args.pool,
        robots=args.robots,
        episodes=args.episodes,
        seed=args.seed,
        discovery=args.discovery,
        profile=args.profile,
        transport=args.transport,
        task=args.task,
        max_cycles=args.max_cycles,
        explore=args.explore,
        learner=args.learner,
        operator_model=args.operator_model,
        checkpoint_every=args.checkpoint_every,
        trials=args.trials,
        out=out,
        operators_at=args.operators_at,
        run_id=args.run_id,
    )
    result = run(config, progress=not args.quiet)
    robots = robot_summary(result.metrics, result.discoveries)
    print(format_tables(robots, result.operators, baseline_summary(result.baselines)))
    print(f"\nwrote {result.out} in {result.wall_s:.1f} s")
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
    study_parser = sub.add_parser("study", help="run a study (multicas study NAME --help)")
    study_parser.add_argument("name", help="study name, e.g. reproduce-seed")
    for name, (_, help_text) in DELEGATED.items():
        sub.add_parser(name, help=help_text, add_help=False)

    if argv and argv[0] in DELEGATED:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        try:
            return _delegate(DELEGATED[argv[0]][0])(argv[1:])
        except MulticasError as err:
            sys.stderr.write(f"multicas {argv[0]}: error: {err}\n")
            return EXIT_USAGE
    if not argv:
        argv = ["run"]
    if argv[0] == "study" and len(argv) > 1 and not argv[1].startswith("-"):
        # Everything after the study's name is the study's own (``multicas study NAME --help`` included).
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        try:
            return _study(argparse.Namespace(name=argv[1]), argv[2:])
        except MulticasError as err:
            sys.stderr.write(f"multicas: error: {err}\n")
            return EXIT_USAGE
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        if args.command == "study":
            return _study(args, [])
        return _run(args)
    except MulticasError as err:
        sys.stderr.write(f"multicas: error: {err}\n")
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
