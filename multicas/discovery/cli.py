"""``multicas discovery``: the shared discovery service as a process, running Algorithm 1 on its store."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from multicas.campus import BUILTIN_CAMPUSES, load_campus
from multicas.discovery.core import OnStep
from multicas.discovery.engine import DiscoveryEngine
from multicas.discovery.service import DiscoveryService
from multicas.errors import ServiceFailure
from multicas.operator_models import DEFAULT_OPERATOR_MODEL, OPERATOR_MODELS
from multicas.planning import warm_up
from multicas.profiles import PROFILES, make_profile_factory, screen_for
from multicas.store import FeedbackStore
from multicas.transport import keys
from multicas.transport.config import add_zenoh_arguments, auth_from_args, config_from_args, open_session
from multicas.transport.process import MAX_SEED, bounded_int, run_service, service_parser, wait_stopped
from multicas.validation import RecordRules

log = logging.getLogger(__name__)

DESCRIPTION = (
    "Store a run's feedback records in SQLite and serve discovery steps over Zenoh until stopped: after "
    "every episode the robots ask for a step, the service runs one pass of Algorithm 1 on every record "
    "stored so far and publishes the versioned feature update when a discriminator is accepted. With the "
    "run's --seed, the service draws exactly what the in-process service of `multicas run` draws."
)


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid number of seconds {text!r}") from None
    if not 0 < value <= 3600:
        raise argparse.ArgumentTypeError(f"{value:g} s is outside (0, 3600]")
    return value


def engine_for(campus: str, profile: str, seed: int, operator_model: str = "pooled") -> DiscoveryEngine:
    """The shared engine a run with root seed ``seed`` would start (the same streams, split the same way)."""
    loaded = load_campus(campus)
    _, _, discovery_seq, *_ = np.random.SeedSequence(seed).spawn(3)
    factory = make_profile_factory(profile, int(discovery_seq.generate_state(1)[0] >> 1))
    return DiscoveryEngine(
        loaded,
        factory,
        np.random.default_rng(discovery_seq),
        operator_model=operator_model,
        screen=screen_for(profile),
    )


def main(
    argv: Sequence[str] | None = None, *, on_step: OnStep | None = None, stop: threading.Event | None = None
) -> int:
    """Run the service; ``on_step`` replaces the algorithm (tests), ``stop`` ends it (tests, from a thread).

    Returns:
        0 on a clean stop, 2 for bad input (one-line error on stderr), 1 if Zenoh cannot open or the
        service gave up (a worker kept failing, e.g. the store cannot be written).
    """
    parser = service_parser("multicas discovery", DESCRIPTION)
    parser.add_argument("--store", required=True, type=Path, help="the SQLite feedback store (created if missing)")
    parser.add_argument("--run", required=True, help="the run id in every Zenoh key (the robots' --run-id)")
    parser.add_argument(
        "--campus",
        default="large",
        help=f"the campus of the run: {', '.join(BUILTIN_CAMPUSES)} or a campus file (default %(default)s)",
    )
    parser.add_argument(
        "--profile", choices=PROFILES, default="ga2m", help="the profile Algorithm 1 trains (default %(default)s)"
    )
    parser.add_argument(
        "--seed", type=bounded_int(0, MAX_SEED), default=0, help="the run's root seed (default %(default)s)"
    )
    parser.add_argument(
        "--operator-model",
        choices=OPERATOR_MODELS,
        default=DEFAULT_OPERATOR_MODEL,
        help="the run's operator model: discovery within groups of operators unless pooled (default %(default)s)",
    )
    parser.add_argument(
        "--wait-timeout",
        type=_seconds,
        default=10.0,
        help="seconds a step waits for the records it expects (default %(default)s)",
    )
    parser.add_argument(
        "--store-only",
        action="store_true",
        help="store and acknowledge records, answer every step with no update (no Algorithm 1)",
    )
    add_zenoh_arguments(parser)

    def serve(args: argparse.Namespace, event: threading.Event) -> None:
        keys.validate_id(args.run, "run")
        config = config_from_args(args)
        campus = load_campus(args.campus)
        auth = auth_from_args(args, run=args.run, role="discovery", what="multicas discovery")
        config = dataclasses.replace(config, auth=auth)
        algorithm = on_step
        if algorithm is None and not args.store_only:
            algorithm = engine_for(args.campus, args.profile, args.seed, args.operator_model).on_step
            # The compiled kernels (the operator types' EM, the solver) loaded before the service is ready:
            # otherwise the first step of the run loads them while the world waits (about 0.2 s).
            warm_up()
        failures: list[str] = []

        def give_up(reason: str) -> None:
            failures.append(reason)
            event.set()

        with (
            FeedbackStore(args.store) as store,
            open_session(config) as session,
            DiscoveryService(
                session,
                store,
                run=args.run,
                on_step=algorithm,
                rules=RecordRules.for_campus(campus),
                wait_timeout_s=args.wait_timeout,
                on_fatal=give_up,
                instance=str(session.zid()),
            ) as service,
        ):
            log.info("ready: discovery service for run %s, store %s", args.run, args.store)
            wait_stopped(event)
            log.info("stopping: %s", service.stats())
        if failures:
            raise ServiceFailure(failures[0])

    return run_service(parser, argv, stop, serve)


if __name__ == "__main__":
    sys.exit(main())
