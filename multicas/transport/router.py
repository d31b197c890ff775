"""``multicas router``: a Zenoh router as a Python process (no zenohd binary exists here).

Start it first in distributed mode; clients (``--connect``) fail fast when no router listens::

    multicas router --listen tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Sequence

from multicas.errors import ConfigError, TransportError
from multicas.transport.config import TransportConfig, open_session
from multicas.transport.process import LOG_LEVELS, configure_logging, stop_on_signals

log = logging.getLogger(__name__)


def router_main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """Run a loopback-only Zenoh router until SIGINT/SIGTERM (or until ``stop`` is set).

    Returns:
        0 on a clean stop, 2 for bad input (one-line error on stderr), 1 if Zenoh cannot open.
    """
    parser = argparse.ArgumentParser(prog="multicas router", description=router_main.__doc__)
    parser.add_argument("--listen", action="append", default=[], metavar="tcp/127.0.0.1:PORT", required=True,
                        help="endpoint to listen on (repeatable; loopback only)")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default="INFO")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    configure_logging(args.log_level)
    try:
        config = TransportConfig(mode="router", listen=tuple(args.listen))
        with stop_on_signals(stop) as event, open_session(config) as session:
            log.info("ready: zenoh router %s listening on %s", session.zid(), ", ".join(args.listen))
            while not event.wait(0.1):
                pass
    except ConfigError as err:
        sys.stderr.write(f"multicas router: error: {err}\n")
        return 2
    except TransportError as err:
        sys.stderr.write(f"multicas router: error: {err}\n")
        return 1
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(router_main())
