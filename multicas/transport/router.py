"""``multicas router``: a Zenoh router as a Python process (no zenohd binary exists here).

Start it first in distributed mode; clients (``--connect``) fail fast when no router listens::

    multicas router --listen tcp/127.0.0.1:7447 --run demo --credentials demo.credentials

With ``--credentials`` the router admits only the file's users (user/password authentication) and
applies the run's access control (:mod:`multicas.transport.security`); ``--insecure`` turns both off.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
from collections.abc import Sequence

from multicas.errors import ConfigError
from multicas.transport.config import TransportConfig, add_security_arguments, auth_from_args, open_session
from multicas.transport.process import run_service, service_parser, wait_stopped

log = logging.getLogger(__name__)


def router_main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """Run a loopback-only Zenoh router until SIGINT/SIGTERM (or until ``stop`` is set).

    Returns:
        0 on a clean stop, 2 for bad input (one-line error on stderr), 1 if Zenoh cannot open.
    """
    parser = service_parser(
        "multicas router",
        "Run a Zenoh router on 127.0.0.1 until stopped (SIGINT or SIGTERM); start it before its clients.",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="tcp/127.0.0.1:PORT",
        required=True,
        help="endpoint to listen on (repeatable; loopback only)",
    )
    parser.add_argument("--run", default=None, help="the run id whose access control the router applies")
    add_security_arguments(parser)

    def serve(args: argparse.Namespace, event: threading.Event) -> None:
        if args.credentials and not args.run:
            raise ConfigError("--credentials needs --run RUN (the run id of the access control)")
        config = TransportConfig(mode="router", listen=tuple(args.listen))
        auth = auth_from_args(args, run=args.run or "-", role="router", what="multicas router")
        config = dataclasses.replace(config, auth=auth)
        with open_session(config) as session:
            log.info("ready: zenoh router %s listening on %s", session.zid(), ", ".join(args.listen))
            wait_stopped(event)
        log.info("router stopped")

    return run_service(parser, argv, stop, serve)


if __name__ == "__main__":
    sys.exit(router_main())
