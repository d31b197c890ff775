"""Health of a service over Zenoh: a liveliness token and a status queryable with its counters.

Every long-running service (discovery, operators) declares

* a liveliness token (the discovery service: ``multicas/{run}/discovery/alive``; each operator its own),
  withdrawn when the service gives up, so that clients notice at once (and a restarted service
  declares it again, which tells the robots to resend what was not acknowledged);
* a queryable ``multicas/{run}/status/{service}/{instance}`` answering a ``service_status`` message::

      {"schema": 1, "type": "service_status", "service": "discovery", "instance": "...",
       "healthy": true, "fatal": null, "counters": {"stored": 120, ...},
       "workers": {"writer": {"alive": true, "restarts": 0}, ...}}

:func:`query_status` asks every service of a run.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from multicas.errors import TransportError
from multicas.messages import decode_message, encode_message, message_field
from multicas.transport import keys

log = logging.getLogger(__name__)

STATUS_KIND = "service_status"

#: What a service reports: (healthy, fatal reason or None, counters, workers).
StatusProvider = Callable[[], tuple[bool, str | None, Mapping[str, int], Mapping[str, Mapping[str, object]]]]


def encode_status(
    service: str,
    instance: str,
    healthy: bool,
    fatal: str | None,
    counters: Mapping[str, int],
    workers: Mapping[str, Mapping[str, object]],
) -> bytes:
    """A ``service_status`` message."""
    body = {
        "service": service,
        "instance": instance,
        "healthy": healthy,
        "fatal": fatal,
        "counters": dict(counters),
        "workers": {k: dict(v) for k, v in workers.items()},
    }
    return encode_message(STATUS_KIND, body)


def decode_status(payload: bytes | str) -> dict[str, Any]:
    """Decode a ``service_status`` message (the fields above, checked); TransportError otherwise."""
    data = decode_message(payload, STATUS_KIND)
    for name in ("service", "instance"):
        message_field(data, STATUS_KIND, name, str)
    message_field(data, STATUS_KIND, "healthy", bool)
    counters = message_field(data, STATUS_KIND, "counters", dict)
    if not all(type(v) is int for v in counters.values()):
        raise TransportError(f"{STATUS_KIND}: counters must be integers")
    workers = message_field(data, STATUS_KIND, "workers", dict)
    if not all(isinstance(v, dict) for v in workers.values()):
        raise TransportError(f"{STATUS_KIND}: workers must be objects")
    fatal = data.get("fatal")
    if fatal is not None and not isinstance(fatal, str):
        raise TransportError(f"{STATUS_KIND}: fatal must be a string or null")
    return data


class HealthEndpoint:
    """A service's liveliness token (optional) and status queryable (see the module docstring).

    Args:
        session: an open Zenoh session (not closed by this object).
        run: the run id.
        service: the service's name ("discovery", "operators").
        instance: which instance of it (unique per process).
        provider: returns the service's health and counters; called on every status query.
        alive_key: the liveliness token to declare, or None.

    Raises:
        TransportError: a declaration failed.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        service: str,
        instance: str,
        provider: StatusProvider,
        alive_key: str | None = None,
    ) -> None:
        self.service, self.instance = service, instance
        self.key = keys.status(run, service, instance)
        self._provider = provider
        self._token: zenoh.LivelinessToken | None = None
        try:
            self._queryable = session.declare_queryable(self.key, self._on_query, complete=True)
            if alive_key is not None:
                self._token = session.liveliness().declare_token(alive_key)
        except zenoh.ZError as err:
            raise TransportError(f"{service}: declaring {self.key} failed: {err}") from err

    def payload(self) -> bytes:
        """The current status message."""
        healthy, fatal, counters, workers = self._provider()
        return encode_status(self.service, self.instance, healthy, fatal, counters, workers)

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                query.reply(self.key, self.payload(), encoding=zenoh.Encoding.APPLICATION_JSON)
            except zenoh.ZError as err:
                log.debug("status reply on %s failed: %s", self.key, err)
            except Exception as err:  # the callback boundary: a status query never kills the session's thread
                log.exception("status of %s failed", self.key)
                with contextlib.suppress(zenoh.ZError):
                    query.reply_err(f"status failed: {type(err).__name__}".encode())

    def withdraw(self) -> None:
        """Undeclare the liveliness token (the service gave up or is closing; idempotent)."""
        token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()
            except zenoh.ZError as err:
                log.debug("undeclaring the liveliness token of %s failed: %s", self.service, err)

    def close(self) -> None:
        """Withdraw the token and undeclare the queryable (idempotent)."""
        self.withdraw()
        try:
            self._queryable.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclaring %s failed: %s", self.key, err)


def query_status(session: zenoh.Session, run: str, timeout_s: float = 2.0) -> list[dict[str, Any]]:
    """The status of every service of ``run`` that answers within ``timeout_s`` (bad replies are skipped)."""
    statuses: list[dict[str, Any]] = []
    try:
        replies = session.get(keys.status_all(run), timeout=timeout_s)
    except zenoh.ZError as err:
        raise TransportError(f"status query for run {run} failed: {err}") from err
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            statuses.append(decode_status(reply.ok.payload.to_bytes()))
        except TransportError as err:
            log.warning("bad status reply: %s", err)
    return statuses
