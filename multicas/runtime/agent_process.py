"""``multicas agent``: one or several robots' CAS agents as a process, driven by ``multicas world`` over Zenoh.

::

    multicas agent --run demo --robot robot_0 --connect tcp/127.0.0.1:7447 --credentials demo.credentials.d/robot_0
    multicas agent --run demo --robots robot_2,robot_3 --connect ... --credentials demo.credentials.d/agents

The process holds a liveliness token (``multicas/{run}/agents/{proc}/alive``, ``proc`` = its first robot),
offers its robots to the world (``join``, repeated until the world answers), builds its agents from the
run's settings the world sends (seeded exactly as in ``multicas run``), then answers every world message:
it starts episodes (and sends each start's plan, which the world scores against the truth for the
metrics: this process never reads the operators' truth, except to hand it to an oracle learner), observes
outcomes, picks actions and hands back its records. With a fleet-wide competence its robots plan with the
profiles the world fitted on every robot's records and sends with the ``end`` and ``reset`` messages
(:mod:`multicas.runtime.fleet_wire`): this process reads no other robot's records. It exits 0 when the
world finishes the run, 1 when the world leaves or stays silent for ``--idle-timeout`` seconds, 2 for bad
input.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from multicas.campus import load_campus
from multicas.errors import ConfigError, MulticasError, TransportError
from multicas.fleet import RelayedFleet
from multicas.planning import warm_up
from multicas.runtime.config import RunConfig
from multicas.runtime.fleet_wire import decode_tables
from multicas.runtime.observations import decode_reset, decode_step
from multicas.runtime.robots import LocalRobots, build_local, robot_index
from multicas.runtime.world_messages import AgentReply, WorldMessage
from multicas.transport.config import TransportConfig, add_security_arguments, auth_from_args, open_session
from multicas.transport.direct import CallbackPublisher, on_zenoh_thread
from multicas.transport.process import run_service, service_parser
from multicas.validation import validate_id
from operators.pool import load_pool

log = logging.getLogger(__name__)

_ROBOT = re.compile(r"robot_(0|[1-9][0-9]{0,3})")
#: How often a process that has not been welcomed offers its robots again.
JOIN_EVERY_S = 0.5
#: How long after the world's token went away its last messages may still arrive.
WORLD_GRACE_S = 2.0


def parse_robots(robot: str | None, robots: str | None) -> list[str]:
    """The robots of ``--robot`` / ``--robots`` (``robot_N`` names, no repeats).

    Raises:
        ConfigError: neither or both given, a bad name, or a repeat (named).
    """
    if bool(robot) == bool(robots):
        raise ConfigError("give --robot ID or --robots ID,ID (one of them)")
    names = [robot] if robot else [r.strip() for r in str(robots).split(",")]
    for name in names:
        if not _ROBOT.fullmatch(name or ""):
            raise ConfigError(f"--robot(s): {name!r} is not a robot id (robot_0, robot_1, ...)")
    if len(set(names)) != len(names):
        raise ConfigError("--robots: a robot appears twice")
    return names


class AgentProcess:
    """The agents of this process and their side of the world protocol (see the module docstring)."""

    def __init__(self, session: zenoh.Session, run: str, robots: Sequence[str], idle_timeout_s: float) -> None:
        self.run, self.robots, self.proc = run, list(robots), robots[0]
        self.idle_timeout_s = idle_timeout_s
        self.local: LocalRobots | None = None
        self.bad_messages = 0
        self._outcome = threading.Event()
        self._failure: Exception | None = None
        #: The latest welcome, for the main thread (building the agents takes long; Zenoh's thread must not).
        self._welcome: WorldMessage | None = None
        self._wake = threading.Event()  # the outcome or a welcome
        self._heard = time.monotonic()
        self._world_left: float | None = None
        prefix = f"multicas/{validate_id(run, 'run')}"
        publisher = session.declare_publisher(
            f"{prefix}/world/action/{self.proc}",
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._pub = CallbackPublisher(publisher, f"agent {self.proc}")
        self._sub = session.declare_subscriber(f"{prefix}/world/step/{self.proc}", on_zenoh_thread(self._on_message))
        liveliness = session.liveliness()
        self._world = liveliness.declare_subscriber(f"{prefix}/world/alive", self._on_world, history=True)
        self._token = liveliness.declare_token(f"{prefix}/agents/{self.proc}/alive")

    def _on_message(self, sample: zenoh.Sample) -> None:
        """Handle one world message on Zenoh's thread (messages come one at a time, in order; handling them
        here saves a hand-over to another thread on every step; :mod:`multicas.transport.direct`)."""
        if self._outcome.is_set():
            return
        try:
            self._take(sample.payload.to_bytes())
        except Exception as err:  # handed to the main thread, which raises it (serve's Raises)
            self._failure = err
            self._outcome.set()
            self._wake.set()

    def _on_world(self, sample: zenoh.Sample) -> None:
        self._world_left = time.monotonic() if sample.kind == zenoh.SampleKind.DELETE else None

    def _reply(self, **fields: Any) -> None:
        self._pub.put(AgentReply(proc=self.proc, **fields).to_json())

    def _take(self, payload: bytes) -> None:
        try:
            message = WorldMessage.from_json(payload)
        except TransportError as err:
            self._bad(str(err))
            return
        self._heard = time.monotonic()
        if message.kind == "finish" and self.local is not None:
            log.info("agent %s: the world finished the run", self.proc)
            self._outcome.set()
            self._wake.set()
            return
        if message.kind == "welcome":  # handled by the main thread: Zenoh's thread sends no keep-alives meanwhile
            self._welcome = message
            self._wake.set()
            return
        self._handle(message)

    def serve(self, stop: threading.Event) -> None:
        """Offer the robots until welcomed; return when the world finishes the run (or ``stop`` is set).

        Raises:
            TransportError: the world left or stayed silent too long. ConfigError: the run's settings are bad.
        """
        offered = 0.0
        while not stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            if self._outcome.is_set():
                if self._failure is not None:
                    raise self._failure
                return
            welcome, self._welcome = self._welcome, None
            if welcome is not None:
                self._handle(welcome)
            now = time.monotonic()
            left = self._world_left
            if left is not None and self.local is not None and now - left > WORLD_GRACE_S:
                raise TransportError(f"the world of run {self.run!r} left before the run finished")
            if now - self._heard > self.idle_timeout_s:
                raise TransportError(f"the world of run {self.run!r} sent nothing for {self.idle_timeout_s:g} s")
            if self.local is None and now - offered >= JOIN_EVERY_S:
                self._reply(kind="join", robots=tuple(self.robots))
                offered = now

    def _bad(self, reason: str) -> None:
        self.bad_messages += 1
        if self.bad_messages <= 20 or self.bad_messages % 100 == 0:
            log.warning("agent %s: bad world message #%d: %s", self.proc, self.bad_messages, reason)

    def _handle(self, message: WorldMessage) -> None:
        if message.kind == "welcome":
            if self.proc in message.procs:
                if self.local is None:
                    self._build(message)
                self._reply(kind="ready", round=message.round)
            return
        local = self.local
        if local is None:
            return
        own = [a for a in self.robots if a in message.robots]
        try:
            if message.fleet and isinstance(local.fleet, RelayedFleet):
                first = next(iter(local.agents.values()))
                local.fleet.install(decode_tables(message.fleet, first.campus, f"{message.kind}: fleet"))
            if message.kind == "end":
                local.end_episode()
            elif message.kind == "reset":
                self._reset(local, message, own)
            else:
                self._step(local, message, own)
        except TransportError as err:
            self._bad(str(err))

    def _build(self, message: WorldMessage) -> None:
        """The agents of this process, from the run's settings (ConfigError for bad ones)."""
        names = {f.name for f in dataclasses.fields(RunConfig)}
        try:
            config = RunConfig(**{k: v for k, v in message.config.items() if k in names})
            campus = load_campus(config.campus)
            pool = load_pool(config.pool, campus)
            run = validate_id(message.run, "run")
        except (TypeError, MulticasError) as err:
            raise ConfigError(f"the run's settings from the world: {err}") from err
        if any(robot_index(r) >= config.robots for r in self.robots):
            raise ConfigError(f"the run has {config.robots} robots; this process drives {', '.join(self.robots)}")
        self.local = build_local(config, campus, pool, run, self.robots, scoring=False)
        log.info("agent %s: %s ready for run %s", self.proc, ", ".join(self.robots), run)

    def _reset(self, local: LocalRobots, message: WorldMessage, own: list[str]) -> None:
        for name, update in message.updates.items():
            if name in local.agents:
                active, version = update.get("active"), update.get("version")
                if not isinstance(active, dict) or not (version is None or type(version) is int):
                    raise TransportError(f"update of {name}: expected active features and a version")
                try:
                    local.agents[name].set_active_features({k: tuple(v) for k, v in active.items()}, version)
                except (ConfigError, TypeError) as err:
                    raise TransportError(f"update of {name}: {err}") from None
        infos: dict[str, Any] = {}
        for a in own:
            decoded = decode_reset(message.robots[a], f"reset of {a}")
            decoded.pop("task")
            infos[a] = decoded
        reports = local.start_agents(message.number, message.trial, infos, message.checkpoint)
        actions = local.act([a for a in message.live if a in local.agents])
        starts = {a: report for a, report in reports.items() if report is not None}
        self._reply(kind="act", round=message.round, actions=actions, starts=starts)

    def _step(self, local: LocalRobots, message: WorldMessage, own: list[str]) -> None:
        records = []
        for a in own:
            info, reward = decode_step(message.robots[a], f"step of {a}", getattr(local.agents[a], "globals", {}))
            record = local.observe_one(a, info, reward)
            if record is not None:
                records.append(record)
        actions = local.act([a for a in message.live if a in local.agents])
        self._reply(kind="act", round=message.round, actions=actions, records=tuple(records))

    def close(self) -> None:
        """Undeclare the token, the subscriptions and the publisher."""
        for entity in (self._token, self._world, self._sub, self._pub):
            try:
                entity.undeclare()
            except zenoh.ZError as err:
                log.warning("agent %s: undeclaring failed: %s", self.proc, err)


def agent_main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """``multicas agent``; returns 0 when the run finished, 1 when the world left, 2 for bad input."""
    parser = service_parser("multicas agent", (__doc__ or "").splitlines()[0])
    parser.add_argument("--robot", default=None, help="the robot this process drives (robot_N)")
    parser.add_argument("--robots", default=None, help="several robots this process drives, comma-separated")
    parser.add_argument("--run", required=True, help="the run id (the world's --run-id)")
    parser.add_argument(
        "--connect", required=True, metavar="tcp/127.0.0.1:PORT", help="the router the world listens through"
    )
    parser.add_argument(
        "--idle-timeout",
        type=float,
        default=900.0,
        help="exit 1 when the world sends nothing for this many seconds (default %(default)s)",
    )
    add_security_arguments(parser)

    def serve(args: argparse.Namespace, event: threading.Event) -> None:
        robots = parse_robots(args.robot, args.robots)
        run = validate_id(args.run, "run")
        if not args.idle_timeout > 0:
            raise ConfigError(f"--idle-timeout must be > 0, got {args.idle_timeout}")
        role = robots[0] if len(robots) == 1 else "agents"
        auth = auth_from_args(args, run=run, role=role, what=f"multicas agent {robots[0]}")
        config = TransportConfig(mode="client", connect=(args.connect,), auth=auth)
        warm_up()  # the planner's kernels, compiled or loaded before the world may wait on this process
        with open_session(config) as session:
            process = AgentProcess(session, run, robots, args.idle_timeout)
            try:
                log.info("ready: agent %s for run %s via %s", ", ".join(robots), run, args.connect)
                process.serve(event)
            finally:
                process.close()

    return run_service(parser, argv, stop, serve)
