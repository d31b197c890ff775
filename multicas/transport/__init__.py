"""Transport: key expressions, loopback-only Zenoh configuration, and the Zenoh clients of the services.

* :mod:`multicas.transport.keys` - the only place key expressions are built.
* :mod:`multicas.transport.config` - :class:`TransportConfig` / :func:`zenoh_config` (scouting off,
  127.0.0.0/8 endpoints only), :func:`open_session`, :func:`peer_cluster`, :func:`wait_until`.
* :mod:`multicas.transport.operator_client` - :class:`OperatorBackend`, :class:`ZenohBackend`.
* :mod:`multicas.transport.records` - :class:`RecordPublisher` (reliable, CongestionControl.BLOCK).
* :mod:`multicas.transport.memory` - the in-memory stand-in for unit tests (import it explicitly).
* :mod:`multicas.transport.direct` - callbacks on Zenoh's own thread, :class:`CallbackPublisher` for their puts.
* :mod:`multicas.transport.router` - ``multicas router`` (:func:`router_main`).

The discovery service itself lives in :mod:`multicas.discovery`, the operator service in
``operators.service`` (multicas never imports operators).
"""

from __future__ import annotations

from multicas.transport import keys
from multicas.transport.config import (
    TransportConfig,
    free_port,
    loopback_endpoint,
    open_session,
    peer_cluster,
    peer_pair,
    wait_until,
    zenoh_config,
)
from multicas.transport.operator_client import OperatorBackend, ZenohBackend
from multicas.transport.records import RecordPublisher

__all__ = [
    "OperatorBackend",
    "RecordPublisher",
    "TransportConfig",
    "ZenohBackend",
    "free_port",
    "keys",
    "loopback_endpoint",
    "open_session",
    "peer_cluster",
    "peer_pair",
    "wait_until",
    "zenoh_config",
]
