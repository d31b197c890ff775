"""``multicas world``: the campus (the PettingZoo env) stepping a run whose robots are agent processes.

::

    multicas world --run-id demo --agents-at tcp/127.0.0.1:7447 --operators-at tcp/127.0.0.1:7447 \\
        --discovery-at tcp/127.0.0.1:7447 --credentials demo.credentials.d/world --out runs/demo

It is ``multicas run`` with the agents elsewhere: the same episode loop, the same operators (asked by the
env as it steps), the same discovery step after every episode and the same run folder (without a resume
point), with :class:`~multicas.runtime.remote.RemoteRobots` standing for the robots. Start the agent
processes (``multicas agent --run RUN --robot ID``) before or after it: it waits ``--join-timeout`` seconds
for every robot to be offered. ``config.json`` gains a ``world`` entry: the agent processes, the missed
actions (the robot waited), the processes that left, bad replies and the round trips.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Sequence

from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.planning import warm_up
from multicas.runtime.config import RunConfig
from multicas.runtime.evaluation import Evaluator
from multicas.runtime.fleet_wire import FleetSender
from multicas.runtime.loop import run
from multicas.runtime.outputs import RunResult
from multicas.runtime.remote import RemoteRobots
from multicas.runtime.robots import Robots, agent_settings, fleet_competence
from multicas.runtime.signals import StopRequest
from multicas.transport.config import TransportConfig, close_quietly, open_raw, parse_endpoint
from multicas.transport.security import load_credentials, warn_insecure
from operators.pool import OperatorPool

#: The default deadline of one step's actions (generous: a refusal makes an agent replan).
STEP_DEADLINE_S = 5.0


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class WorldSettings:
    """How the world meets its agent processes.

    Attributes:
        agents_at: the router endpoint the agent processes connect to.
        step_deadline_s: how long a step waits for the actions (then the missing robots wait).
        join_timeout_s: how long the world waits for every robot to be offered by a process.
        start_deadline_s: how long a reset waits for the robots' starts (planning, scoring, refits).
    """

    agents_at: str
    step_deadline_s: float = STEP_DEADLINE_S
    join_timeout_s: float = 60.0
    start_deadline_s: float = 300.0

    def __post_init__(self) -> None:
        try:
            parse_endpoint(self.agents_at, listen=False)
        except ConfigError as err:
            raise ConfigError(f"--agents-at: {err}") from None
        for name in ("step_deadline_s", "join_timeout_s", "start_deadline_s"):
            value = getattr(self, name)
            if not 0 < value <= 86_400:
                flag = "--" + name.removesuffix("_s").replace("_", "-")
                raise ConfigError(f"{flag} must be in (0, 86400] seconds, got {value!r}")


def run_world(
    config: RunConfig,
    settings: WorldSettings,
    *,
    progress: bool = True,
    stop: StopRequest | None = None,
    existing: str = "refuse",
) -> RunResult:
    """Run ``config`` with its robots in agent processes (see the module docstring).

    Raises:
        ConfigError: bad input (no run id, no credentials, memory transport, --resume).
        TransportError: the agents did not come, or the run's own transport failed.
    """
    if config.transport != "zenoh":
        raise ConfigError("multicas world needs --transport zenoh (the agents talk over Zenoh)")
    if not config.run_id:
        raise ConfigError("multicas world needs --run-id RUN (the agents' --run)")
    if config.insecure:
        warn_insecure(f"world of run {config.run_id}")
        auth = None
    elif not config.credentials:
        raise ConfigError("multicas world needs --credentials FILE (multicas credentials) or --insecure")
    else:
        auth = load_credentials(config.credentials).auth(config.run_id, "world")
    session = open_raw(TransportConfig(mode="client", connect=(settings.agents_at,), auth=auth))

    def factory(cfg: RunConfig, campus: Campus, pool: OperatorPool, run_name: str, names: Sequence[str]) -> Robots:
        evaluator = Evaluator(campus, pool, agent_settings(cfg).costs)

        # The truth the starts are scored on, solved while the agent processes start up (the world waits anyway),
        # and every compiled kernel loaded (the fleet's operator types run the EM loop in the first episode).
        def warm_all() -> None:
            warm_up()
            evaluator.warm(range(len(names)))

        warm = threading.Thread(target=warm_all, name="truth-warm-up", daemon=True)
        warm.start()
        # The fleet learns from the records alone; of the evaluator it takes the campus's complete model (its
        # structure: which contexts exist), never the truth.
        fleet = fleet_competence(cfg, campus)
        robots = RemoteRobots(
            session,
            run_name,
            names,
            dataclasses.asdict(cfg),
            campus,
            evaluator=evaluator,
            step_deadline_s=settings.step_deadline_s,
            start_deadline_s=settings.start_deadline_s,
            join_timeout_s=settings.join_timeout_s,
            fleet=None if fleet is None else FleetSender(fleet, campus, evaluator.complete, names),
        )
        try:
            robots.connect()
        except BaseException:
            robots.close()
            raise
        finally:
            warm.join()  # the evaluator is not shared between threads: the first start waits for it
        return robots

    try:
        return run(config, progress=progress, stop=stop, existing=existing, robots_factory=factory)
    finally:
        close_quietly(session)
