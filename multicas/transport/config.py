"""Zenoh configuration on loopback only, sessions, and small waiting helpers.

Zenoh's defaults are unsafe for this project: multicast scouting on 224.0.0.224, gossip on, and
listening on every interface. Every config multicas builds therefore goes
through :class:`TransportConfig`, which

* disables ``scouting/multicast`` and ``scouting/gossip``,
* sets ``listen/endpoints`` and ``connect/endpoints`` to exactly the given endpoints (an empty list
  means "do not listen" / "do not connect"; it never falls back to the all-interfaces default),
* accepts only ``tcp/<IPv4 in 127.0.0.0/8>:<port>`` endpoints, and raises
  :class:`~multicas.errors.ConfigError` for anything else (host names, IPv6, other addresses).

Example:
    >>> with peer_cluster(2) as (a, b):          # doctest: +SKIP
    ...     b.get("multicas/run/discovery/step", timeout=1.0)

Waiting is by polling against a deadline (:func:`wait_until`), never by fixed sleeps.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import logging
import socket
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass

import zenoh

from multicas.errors import ConfigError, TransportError
from multicas.transport.security import Auth, load_credentials, warn_insecure

log = logging.getLogger(__name__)

MODES: tuple[str, ...] = ("peer", "client", "router")
PROTOCOLS: tuple[str, ...] = ("tcp",)
LOOPBACK = ipaddress.IPv4Network("127.0.0.0/8")


def parse_endpoint(endpoint: str, *, listen: bool) -> tuple[str, str, int]:
    """Split and check a loopback endpoint ``tcp/127.x.y.z:port``.

    Args:
        endpoint: the Zenoh endpoint string.
        listen: True for a listen endpoint (port 0 = any free port is allowed).

    Returns:
        (protocol, host, port).

    Raises:
        ConfigError: the endpoint is malformed, uses another protocol, or its host is not a literal
            IPv4 address in 127.0.0.0/8.
    """
    where = f"endpoint {endpoint!r}"
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ConfigError(f"{where}: expected tcp/127.0.0.1:PORT")
    if any(c in endpoint for c in "?#") or any(c.isspace() for c in endpoint):
        raise ConfigError(f"{where}: metadata, configuration suffixes and spaces are not allowed")
    protocol, _, address = endpoint.partition("/")
    if protocol not in PROTOCOLS:
        raise ConfigError(f"{where}: protocol {protocol!r} is not allowed (only {', '.join(PROTOCOLS)})")
    host, sep, port_text = address.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"{where}: expected HOST:PORT after {protocol}/")
    try:
        ip = ipaddress.IPv4Address(host)
    except ipaddress.AddressValueError as err:
        raise ConfigError(f"{where}: host {host!r} is not a literal IPv4 loopback address (127.0.0.0/8)") from err
    if ip not in LOOPBACK:
        raise ConfigError(f"{where}: host {host} is outside 127.0.0.0/8; only loopback is allowed")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"{where}: port {port_text!r} is not a number in 0..65535")
    port = int(port_text)
    if port == 0 and not listen:
        raise ConfigError(f"{where}: cannot connect to port 0")
    return protocol, str(ip), port


@dataclass(frozen=True, slots=True, kw_only=True)
class TransportConfig:
    """A validated loopback-only Zenoh configuration.

    Attributes:
        mode: "peer" (default; the embedded single-process setup), "client" (connects to a router)
            or "router".
        listen: endpoints to listen on (``tcp/127.0.0.1:PORT``); empty = do not listen.
        connect: endpoints to connect to; empty = do not connect.
        lease_s: optional link lease in seconds; a hung peer is declared gone after this long
            (Zenoh's default is 10 s).
        connect_timeout_s: optional time a client waits for its router when opening.
        auth: user/password authentication (and, when the session listens, the dictionary of every
            user it admits and the access control it enforces); None = no authentication.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_s: float | None = None
    connect_timeout_s: float | None = None
    auth: Auth | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"zenoh mode {self.mode!r} is not one of {', '.join(MODES)}")
        if isinstance(self.listen, str) or isinstance(self.connect, str):
            raise ConfigError("listen and connect take a sequence of endpoints, not a string")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))
        for endpoint in self.listen:
            parse_endpoint(endpoint, listen=True)
        for endpoint in self.connect:
            parse_endpoint(endpoint, listen=False)
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh client mode needs at least one --connect endpoint")
        for name in ("lease_s", "connect_timeout_s"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float) and value > 0):
                raise ConfigError(f"{name} must be a positive number of seconds, got {value!r}")

    def to_zenoh(self) -> zenoh.Config:
        """Build the :class:`zenoh.Config` (scouting off, exactly these endpoints)."""
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        # Do not wait in open() for the connected sessions' initial declarations (Zenoh's default waits): on
        # loopback a third of the opens that connect stalled exactly 500 ms for them, and every piece here
        # waits for what it needs itself (liveliness, matching); a first put or get still arrives (tested).
        config.insert_json5("open/return_conditions/declares", "false")
        if self.lease_s is not None:
            config.insert_json5("transport/link/tx/lease", json.dumps(int(self.lease_s * 1000)))
        if self.connect_timeout_s is not None:
            config.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout_s * 1000)))
        if self.auth is not None:
            for key, value in self.auth.settings(listening=bool(self.listen)):
                config.insert_json5(key, value)
        return config


def zenoh_config(
    mode: str = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    *,
    auth: Auth | None = None,
    **options: float | None,
) -> zenoh.Config:
    """A loopback-only :class:`zenoh.Config`; see :class:`TransportConfig` (``options``: lease_s, ...).

    Raises:
        ConfigError: an endpoint is not on 127.0.0.0/8, or another setting is invalid.
    """
    unknown = sorted(set(options) - {"lease_s", "connect_timeout_s"})
    if unknown:
        raise ConfigError(f"zenoh_config: unknown option {unknown[0]!r}")
    return TransportConfig(
        mode=mode,
        listen=tuple(listen),
        connect=tuple(connect),
        auth=auth,
        lease_s=options.get("lease_s"),
        connect_timeout_s=options.get("connect_timeout_s"),
    ).to_zenoh()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:{port}``."""
    return f"tcp/127.0.0.1:{int(port)}"


def wait_until(predicate: Callable[[], bool], timeout_s: float, *, interval_s: float = 0.0005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` has passed; returns its last value.

    The polling interval starts at ``interval_s`` and doubles up to 20 ms, so short waits are fast
    and long waits do not spin.
    """
    deadline = time.monotonic() + timeout_s
    delay = interval_s
    while True:
        if predicate():
            return True
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return bool(predicate())
        time.sleep(min(delay, remaining))
        delay = min(delay * 2, 0.02)


def is_matched(entity: zenoh.Publisher | zenoh.Querier) -> bool:
    """Whether a publisher (querier) has a matching subscriber (queryable) right now.

    zenoh 1.10 returns a :class:`zenoh.MatchingStatus` here although its stubs declare a bool.
    """
    status: object = entity.matching_status
    if isinstance(status, zenoh.MatchingStatus):
        return bool(status.matching)
    return bool(status)


def open_raw(config: TransportConfig | zenoh.Config) -> zenoh.Session:
    """Open a session (the caller closes it); ZError becomes TransportError."""
    zconfig = config.to_zenoh() if isinstance(config, TransportConfig) else config
    try:
        return zenoh.open(zconfig)
    except zenoh.ZError as err:
        raise TransportError(f"cannot open a Zenoh session: {err}") from err


def close_quietly(session: zenoh.Session) -> None:
    """Close ``session``; a failure to close is logged, not raised (we are shutting down anyway)."""
    try:
        session.close()
    except zenoh.ZError as err:
        log.warning("closing a Zenoh session failed: %s", err)


@contextlib.contextmanager
def open_session(config: TransportConfig | zenoh.Config | None = None) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and always close it.

    Args:
        config: a TransportConfig or a zenoh.Config built by :func:`zenoh_config`; None is a peer that
            neither listens nor connects (``TransportConfig()``).

    Raises:
        ConfigError: invalid settings. TransportError: Zenoh refused to open (e.g. a client whose
            router is not reachable).
    """
    session = open_raw(TransportConfig() if config is None else config)
    try:
        yield session
    finally:
        close_quietly(session)


def wait_connected(session: zenoh.Session, zids: Iterable[object], timeout_s: float = 5.0) -> None:
    """Wait until ``session`` has a transport to every session id in ``zids`` (peers or routers).

    Raises:
        TransportError: not connected in time.
    """
    wanted = {str(z) for z in zids}

    def connected() -> bool:
        info = session.info
        seen = {str(z) for z in info.peers_zid()} | {str(z) for z in info.routers_zid()}
        return wanted <= seen

    if not wait_until(connected, timeout_s):
        raise TransportError(f"session {session.zid()} did not connect to {sorted(wanted)} within {timeout_s} s")


@contextlib.contextmanager
def peer_cluster(
    n: int, *, timeout_s: float = 5.0, attempts: int = 3, auths: Sequence[Auth | None] | None = None
) -> Iterator[list[zenoh.Session]]:
    """``n`` peer sessions in this process, fully meshed on loopback (no router, no scouting).

    Session ``i`` listens on a free port (except the last) and connects to every earlier session,
    because with gossip off peers only talk to peers they are linked to. Returns once every
    session sees all the others; every session is closed on exit. ``auths[i]`` is how session ``i``
    authenticates (and what it enforces as a listener); None = no authentication.

    Raises:
        ConfigError: n < 1 or ``auths`` of another length. TransportError: the mesh did not form in time.
    """
    if n < 1:
        raise ConfigError(f"peer_cluster needs n >= 1, got {n}")
    if auths is not None and len(auths) != n:
        raise ConfigError(f"peer_cluster: {len(auths)} auths for {n} sessions")
    sessions: list[zenoh.Session] = []
    try:
        endpoints: list[str] = []
        for i in range(n):
            listen = i < n - 1
            for attempt in range(attempts):
                endpoint = loopback_endpoint(free_port()) if listen else None
                try:
                    session = open_raw(
                        TransportConfig(
                            listen=(endpoint,) if endpoint else (),
                            connect=tuple(endpoints),
                            auth=None if auths is None else auths[i],
                        )
                    )
                except TransportError:
                    if attempt == attempts - 1:
                        raise
                    log.debug("port race on %s, retrying", endpoint)
                    continue
                break
            sessions.append(session)
            if endpoint:
                endpoints.append(endpoint)
        for i, session in enumerate(sessions):
            wait_connected(session, [s.zid() for j, s in enumerate(sessions) if j != i], timeout_s)
        yield sessions
    finally:
        for session in reversed(sessions):
            close_quietly(session)


@contextlib.contextmanager
def peer_pair(*, timeout_s: float = 5.0) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two connected peer sessions in this process (see :func:`peer_cluster`)."""
    with peer_cluster(2, timeout_s=timeout_s) as (a, b):
        yield a, b


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared ``--mode/--listen/--connect`` flags (loopback endpoints only)."""
    group = parser.add_argument_group("zenoh (loopback only)")
    group.add_argument(
        "--mode", choices=MODES, default=None, help="zenoh mode (default: client with only --connect, else peer)"
    )
    group.add_argument(
        "--listen", action="append", default=[], metavar="tcp/127.0.0.1:PORT", help="endpoint to listen on (repeatable)"
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="tcp/127.0.0.1:PORT",
        help="endpoint to connect to (repeatable)",
    )
    add_security_arguments(group)


def add_security_arguments(group: argparse._ArgumentGroup | argparse.ArgumentParser) -> None:
    """Add ``--credentials FILE`` and ``--insecure`` (one of them is required by :func:`auth_from_args`)."""
    group.add_argument(
        "--credentials",
        default=None,
        metavar="FILE",
        help="the run's credentials file (made by `multicas credentials`, mode 0600): authenticate with it "
        "and, when listening, admit only its users under the run's access control",
    )
    group.add_argument(
        "--insecure",
        action="store_true",
        help="no authentication and no access control (debugging only; logged as a warning)",
    )


def auth_from_args(args: argparse.Namespace, *, run: str, role: str, what: str) -> Auth | None:
    """The :class:`Auth` of ``--credentials`` for a session of ``role``; None with ``--insecure`` (logged).

    Raises:
        ConfigError: neither or both flags given, or a bad credentials file.
    """
    credentials, insecure = getattr(args, "credentials", None), bool(getattr(args, "insecure", False))
    if credentials and insecure:
        raise ConfigError("give either --credentials FILE or --insecure, not both")
    if insecure:
        warn_insecure(what)
        return None
    if not credentials:
        raise ConfigError("give --credentials FILE (made by `multicas credentials`) or --insecure (debugging only)")
    return load_credentials(credentials).auth(run, role)


def config_from_args(
    args: argparse.Namespace,
    *,
    default_mode: str | None = None,
    require_endpoint: bool = True,
    auth: Auth | None = None,
) -> TransportConfig:
    """The TransportConfig for flags added by :func:`add_zenoh_arguments` (``auth``: see :func:`auth_from_args`).

    Raises:
        ConfigError: no endpoint given (when required) or an invalid endpoint.
    """
    listen: Sequence[str] = args.listen or ()
    connect: Sequence[str] = args.connect or ()
    if require_endpoint and not listen and not connect:
        raise ConfigError("give --listen tcp/127.0.0.1:PORT or --connect tcp/127.0.0.1:PORT")
    mode = args.mode or default_mode or ("client" if connect and not listen else "peer")
    return TransportConfig(mode=mode, listen=tuple(listen), connect=tuple(connect), auth=auth)
