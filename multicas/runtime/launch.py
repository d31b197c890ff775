"""``multicas launch TOPOLOGY.toml``: start a run's pieces as processes over one router, supervise, stop.

A topology file names the run and how its pieces are spread::

    [run]                      # the settings of `multicas run` (campus, pool, robots, episodes, seed, ...)
    campus = "small"
    robots = 2
    episodes = 3
    out = "runs/demo"          # the run folder, as `multicas run --out` writes it
    run_id = "demo"

    [router]
    listen = "tcp/127.0.0.1:7447"   # optional (default: a free port)

    [[operators]]              # one process per table (default: one process for the whole pool)
    ids = ["op_paper"]
    [[operators]]
    ids = ["op_cautious", "op_daytime"]

    [discovery]
    process = true             # the shared discovery service as a process of its own (default true)

    [agents]
    processes = 2              # agent processes the robots are split across (default: one per robot)
    step_deadline = 5.0        # seconds the world waits for a step's actions (default 5)

The launcher writes fresh credentials (0600) into the run folder (or uses ``credentials = FILE`` of the
``[run]`` table) and one file per identity into ``credentials.d/``: the router gets the whole file (its
dictionary), every other piece only its own identity (an agent process of one robot is ``robot_N``, one of
several robots ``agents``). It starts the router, then the operators, the discovery service and the agent
processes side by side, waits for each one's ready line, then starts the world (``multicas world
--operators-at ROUTER --discovery-at ROUTER --agents-at ROUTER``: the env stepping the run, which writes the
run folder) with its live progress bar. A piece that exits while the run goes on is reported by name and
makes the launch exit 1: without the router or the discovery service the run is stopped at once (its
finished episodes are kept); without an operators process it carries on with the other operators, as a
run does when an operator leaves; without an agent process the world carries on, its robots waiting.
SIGINT / SIGTERM stop the world first (it writes what it finished), then the pieces, newest first.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import FrameType
from typing import Any

from multicas.errors import ConfigError, MulticasError, TransportError
from multicas.planning import warm_up
from multicas.runtime.config import RunConfig
from multicas.runtime.folder import LAUNCH_FILES
from multicas.transport.config import free_port, loopback_endpoint, parse_endpoint
from multicas.transport.process import ServiceProcess
from multicas.transport.security import (
    CREDENTIALS_FILE,
    generate_credentials,
    identities,
    load_credentials,
    split_credentials,
)

log = logging.getLogger(__name__)

#: Settings of ``[run]`` that belong to the launcher, not to the run's own flags.
_LAUNCHER_OWNED = ("transport", "operators_at", "discovery_at", "out", "run_id", "credentials", "insecure")
#: How long a piece may take to log its ready line.
READY_TIMEOUT_S = 60.0
#: Zenoh's thread pools in every launched piece (``ZENOH_RUNTIME``, unless the caller's environment sets it):
#: every pool handed over to the application's one. A piece is one of some 20 processes on a few cores, and
#: Zenoh's default (six worker threads: rx 2, tx, net, acc, app) hands each message between threads.
#: Measured with ``benchmarks/distributed.py``'s topology (16 agent processes), 6 interleaved pairs: 75-90
#: -> 78-96 env steps/s (medians 80 -> 89), better in 5 of 6; a bare fan-out to 16 processes and back:
#: 488-494 -> 537-540 rounds/s, p99 3.4-3.7 -> 2.8 ms.
PIECE_RUNTIME = "(rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app))"
#: The router's: the same, but transmission keeps its own thread. A router forwards from its receiving task, and
#: a message of more than one batch (64 KiB) waits there until transmission frees a batch: on one shared
#: thread, for good (measured: through a router on PIECE_RUNTIME a 100 KB message never arrived, a 60 KB one
#: did; through this one 1 MB did, the largest world message or reply there is). Its cost, interleaved launches of
#: ``benchmarks/distributed.py``: the router's CPU per env step 0.76 -> 0.92 ms, env steps/s 0.99x.
ROUTER_RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app))"


def piece_environment(runtime: str = PIECE_RUNTIME) -> dict[str, str]:
    """The environment of a launched piece: this process's, with ``runtime`` (:data:`PIECE_RUNTIME`, or
    :data:`ROUTER_RUNTIME` for the router) as a default."""
    env = dict(os.environ)
    env.setdefault("ZENOH_RUNTIME", runtime)
    return env


@dataclass(frozen=True, slots=True, kw_only=True)
class Topology:
    """Which processes a run is made of (see the module docstring)."""

    run: RunConfig
    router: str = ""
    operators: tuple[tuple[str, ...], ...] = ((),)
    discovery_process: bool = True
    agent_processes: int = 0
    step_deadline_s: float = 5.0
    source: str = "topology"

    def __post_init__(self) -> None:
        if not self.run.out:
            raise ConfigError(f"{self.source}: [run] needs out = FOLDER (the run folder)")
        if self.router:
            try:
                parse_endpoint(self.router, listen=False)
            except ConfigError as err:
                raise ConfigError(f"{self.source}: [router] listen: {err}") from None
        if self.run.discovery != "shared" and self.discovery_process:
            raise ConfigError(f"{self.source}: [discovery] process = true needs the run's discovery = 'shared'")
        if not 0 <= self.agent_processes <= self.run.robots:
            raise ConfigError(f"{self.source}: [agents] processes must be in 1..{self.run.robots} (the robots)")
        if not 0 < self.step_deadline_s <= 86_400:
            raise ConfigError(f"{self.source}: [agents] step_deadline must be in (0, 86400] seconds")

    def agent_groups(self) -> list[list[str]]:
        """The robots of each agent process: contiguous runs of ``robot_0`` .., as even as they divide."""
        n = self.agent_processes or self.run.robots
        names = [f"robot_{i}" for i in range(self.run.robots)]
        size, extra = divmod(len(names), n)
        groups, at = [], 0
        for k in range(n):
            take = size + (k < extra)
            groups.append(names[at : at + take])
            at += take
        return groups


def _table(data: Mapping[str, Any], name: str, allowed: Sequence[str], source: str) -> dict[str, Any]:
    value = data.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    unknown = sorted(set(value) - set(allowed))
    if unknown:
        raise ConfigError(f"{source}: [{name}] has unknown key {unknown[0]!r} (known: {', '.join(allowed)})")
    return value


def load_topology(path: str | Path) -> Topology:
    """Read and check a topology file.

    Raises:
        ConfigError: a missing file, broken TOML, an unknown table or key, or a bad value (all named).
    """
    source = str(path)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{source}: no such topology file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"{source}: {err}") from err
    unknown = sorted(set(data) - {"run", "router", "operators", "discovery", "agents"})
    if unknown:
        raise ConfigError(f"{source}: unknown table {unknown[0]!r} (known: run, router, operators, discovery, agents)")
    run_keys = [f.name for f in fields(RunConfig) if f.name not in ("transport", "operators_at", "discovery_at")]
    settings = _table(data, "run", run_keys, source)
    router = _table(data, "router", ["listen"], source).get("listen", "")
    discovery = _table(data, "discovery", ["process"], source).get("process", True)
    agents = _table(data, "agents", ["processes", "step_deadline"], source)
    processes, deadline = agents.get("processes", 0), agents.get("step_deadline", 5.0)
    if "processes" in agents and (type(processes) is not int or processes < 1):
        raise ConfigError(f"{source}: [agents] processes must be a positive integer")
    if isinstance(deadline, bool) or not isinstance(deadline, int | float):
        raise ConfigError(f"{source}: [agents] step_deadline must be a number of seconds")
    raw_ops = data.get("operators", [{}])
    if not isinstance(raw_ops, list) or not all(isinstance(t, dict) and set(t) <= {"ids"} for t in raw_ops):
        raise ConfigError(f"{source}: [[operators]] tables take one key, ids = [operator ids]")
    groups = []
    for table in raw_ops:
        ids = table.get("ids", [])
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise ConfigError(f"{source}: [[operators]] ids must be a list of operator ids")
        groups.append(tuple(ids))
    if not isinstance(router, str) or not isinstance(discovery, bool):
        raise ConfigError(f"{source}: [router] listen must be a string and [discovery] process a boolean")
    try:
        run = RunConfig(**{**settings, "transport": "zenoh"})
    except (ConfigError, TypeError) as err:
        raise ConfigError(f"{source}: [run]: {err}") from err
    return Topology(
        run=run,
        router=router,
        operators=tuple(groups),
        discovery_process=discovery,
        agent_processes=processes,
        step_deadline_s=float(deadline),
        source=source,
    )


def default_topology(config: RunConfig) -> Topology:
    """The topology of ``multicas run --processes``: a router, the operators, the discovery service, the world
    and one agent process per robot."""
    return Topology(run=config, source="multicas run --processes")


def _flags(values: Mapping[str, Any]) -> list[str]:
    out: list[str] = []
    defaults = asdict(RunConfig())
    for name, value in values.items():
        if name in _LAUNCHER_OWNED or value == defaults.get(name):
            continue
        flag = "--" + name.replace("_", "-")
        out += [flag] if value is True else [flag, str(value)]
    return out


@dataclass(slots=True)
class Launch:
    """The running pieces of one topology (see :func:`launch`)."""

    topology: Topology
    pieces: dict[str, ServiceProcess] = field(default_factory=dict)
    run: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        """Start the router, the services and then the run (raises TransportError if a piece does not come up)."""
        config, out = self.topology.run, Path(self.topology.run.out)
        out.mkdir(parents=True, exist_ok=True)
        run_id = config.run_id or f"{Path(config.campus).stem}-s{config.seed}"
        own: dict[str, list[str]] = {}  # role -> its security flags
        groups = self.topology.agent_groups()
        roles = ["router", "operators", "discovery", "world", *(g[0] if len(g) == 1 else "agents" for g in groups)]
        if config.insecure:
            own = {role: ["--insecure"] for role in roles}
        else:
            path = Path(config.credentials) if config.credentials else out / CREDENTIALS_FILE
            if config.credentials:
                table = load_credentials(path)
            else:
                table = generate_credentials(path, identities(config.robots), overwrite=True)
            # The router admits every identity; each other piece gets only its own password.
            files = split_credentials(table, out / f"{CREDENTIALS_FILE}.d")
            own = {role: ["--credentials", str(files.get(role, files["agents"]))] for role in roles[1:]}
            own["router"] = ["--credentials", str(path)]
        router = self.topology.router or loopback_endpoint(free_port())
        common = ["--run", run_id, "--campus", config.campus]
        self._start({"router": ["router", "--listen", router, "--run", run_id, *own["router"]]}, ROUTER_RUNTIME)
        services: dict[str, list[str]] = {}
        for n, ids in enumerate(self.topology.operators):
            chosen = [x for i in ids for x in ("--operator", i)]
            name = f"operators-{n}" if len(self.topology.operators) > 1 else "operators"
            services[name] = [
                "operators",
                *common,
                *own["operators"],
                "--pool",
                config.pool,
                "--seed",
                str(config.seed),
            ]
            services[name] += ["--connect", router, *chosen]
        run_flags = ["--operators-at", router, "--agents-at", router, "--run-id", run_id, "--out", str(out)]
        run_flags += [*own["world"], "--step-deadline", str(self.topology.step_deadline_s)]
        for group in groups:
            role = group[0] if len(group) == 1 else "agents"
            args = ["agent", "--run", run_id, "--robots", ",".join(group), "--connect", router, *own[role]]
            services[f"agent-{group[0]}"] = args
        if self.topology.discovery_process:
            args = ["discovery", *common, *own["discovery"], "--store", str(out / "discovery.sqlite")]
            args += ["--seed", str(config.seed)]
            args += ["--profile", config.profile, "--operator-model", config.operator_model, "--connect", router]
            services["discovery"] = args
            run_flags += ["--discovery-at", router]
        warm_up()  # compile the planner once here, so that the agent processes all load it from the cache
        self._start(services)
        argv = [sys.executable, "-m", "multicas.cli", "world", *_flags(asdict(config)), *run_flags]
        log.info("starting the world: %s", " ".join(argv[3:]))
        self.run = subprocess.Popen(argv, stdin=subprocess.DEVNULL, env=piece_environment())

    def _start(self, pieces: Mapping[str, list[str]], runtime: str = PIECE_RUNTIME) -> None:
        """Start ``pieces`` (name -> ``multicas`` arguments) side by side and wait until each is ready."""
        log.info("starting %s", ", ".join(pieces))

        def start(args: list[str]) -> ServiceProcess:
            return ServiceProcess(
                ["-m", "multicas.cli", *args], ready_timeout_s=READY_TIMEOUT_S, env=piece_environment(runtime)
            )

        with ThreadPoolExecutor(max_workers=max(len(pieces), 1)) as pool:
            futures = {name: pool.submit(start, args) for name, args in pieces.items()}
        failures = []
        for name, future in futures.items():
            try:
                self.pieces[name] = future.result()
            except TransportError as err:
                failures.append(f"{name}: {err}")
        if failures:
            raise TransportError("; ".join(failures))

    def supervise(self, poll_s: float = 0.2) -> int:
        """Wait for the run, reporting every piece that dies; returns the exit code (see the module docstring).

        Without the router or the discovery service the run cannot go on: it is stopped at once. Without an
        operators process it goes on with the other operators (as a run does when an operator leaves); the
        launch then ends non-zero all the same, because a piece is missing.
        """
        run = self.run
        if run is None:
            raise TransportError("the run was not started")
        dead: set[str] = set()
        while True:
            code = run.poll()
            for name, piece in self.pieces.items():
                if name in dead or piece.returncode is None:
                    continue
                if name.startswith("agent-") and piece.returncode == 0:
                    continue  # the world finished the run and let it go
                dead.add(name)
                tail = " | ".join(piece.lines[-3:])
                sys.stderr.write(f"multicas launch: {name} exited with code {piece.returncode} ({tail})\n")
                if code is None and not name.startswith(("operators", "agent-")):
                    self.stop_run()
                    return 1
            if code is not None:
                return code or int(bool(dead))
            time.sleep(poll_s)

    def stop_run(self, timeout_s: float = 60.0) -> None:
        """SIGTERM the run (it writes its finished episodes) and wait; SIGKILL if it does not end."""
        run = self.run
        if run is not None and run.poll() is None:
            run.send_signal(signal.SIGTERM)
            try:
                run.wait(timeout_s)
            except subprocess.TimeoutExpired:
                run.kill()
                run.wait(timeout_s)

    def stop(self) -> None:
        """Stop the run, then every piece, newest first."""
        self.stop_run()
        for piece in reversed(list(self.pieces.values())):
            piece.stop()


def launch(topology: Topology) -> int:
    """Run ``topology`` to its end; returns the exit code (the run's; 1 if a piece died; 130/143 on signals).

    Raises:
        ConfigError: the run folder holds something already.
    """
    out = Path(topology.run.out)
    if out.is_dir() and any(p.name not in LAUNCH_FILES for p in out.iterdir()):
        raise ConfigError(f"--out {out}: the folder is not empty (a launch starts a fresh run)")
    job = Launch(topology)
    stopped: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        stopped.append(signum)
        job.stop_run()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        job.start()
        code = job.supervise()
    except TransportError as err:
        sys.stderr.write(f"multicas launch: error: {err}\n")
        code = 1
    finally:
        job.stop()
        for sig, old in previous.items():
            signal.signal(sig, old)
    return 128 + stopped[0] if stopped else code


def launch_main(argv: Sequence[str] | None = None) -> int:
    """``multicas launch TOPOLOGY.toml``; returns the exit code (2 with one line for a bad topology)."""
    from multicas.transport.process import OneLineParser

    parser = OneLineParser(prog="multicas launch", description=(__doc__ or "").splitlines()[0])
    parser.add_argument("topology", help="the topology file (TOML)")
    try:
        args = parser.parse_args(argv)
        topology = load_topology(args.topology)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    except MulticasError as err:
        sys.stderr.write(f"multicas launch: error: {err}\n")
        return 2
    return launch(topology)
