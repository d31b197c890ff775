"""The run's wiring: the operator pool as an authority, the discovery engines, the transport between them."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping

import numpy as np

from multicas.campus import Campus
from multicas.discovery import DiscoveryEngine
from multicas.discovery.messages import FeatureUpdate
from multicas.errors import ConfigError
from multicas.feedback import FeedbackRecord
from multicas.profiles import make_profile_factory, screen_for
from multicas.runtime.config import RunConfig
from multicas.runtime.outputs import MetricsRow, discovery_row
from multicas.runtime.robots import FeatureTaker
from multicas.runtime.transports import TRANSPORT_FACTORIES, TransportSetup
from operators.authority import PoolAuthority
from operators.pool import OperatorPool

log = logging.getLogger(__name__)

#: The discovery engines of a run: the shared one (or None) and one per robot (or none).
Engines = tuple[DiscoveryEngine | None, dict[str, DiscoveryEngine]]


class Wiring:
    """Who answers the robots, who discovers features for them, and how records get there.

    Discovery is shared (one engine behind the run's discovery service, fed by every robot), per robot
    (one engine per robot on its own records, in process), or off. The transport is picked from
    :data:`~multicas.runtime.transports.TRANSPORT_FACTORIES` by ``config.transport``.
    """

    def __init__(
        self,
        config: RunConfig,
        campus: Campus,
        pool: OperatorPool,
        run_name: str,
        answer_seed: int,
        discovery_seq: np.random.SeedSequence,
        *,
        resumed: Engines | None = None,
        published: int = 0,
    ) -> None:
        self.pool = pool
        #: How many feedback records the run has published (all of them are in the store after a step).
        self.published = published
        self._pending: list[FeedbackRecord] = []
        #: Every record this process published, in order.
        self.records: list[FeedbackRecord] = []
        factory = make_profile_factory(config.profile, int(discovery_seq.generate_state(1)[0] >> 1))
        self.shared: DiscoveryEngine | None = None
        self.per_robot: dict[str, DiscoveryEngine] = {}
        if resumed is not None and config.discovery_at:
            raise ConfigError("--resume does not support --discovery-at (the external service holds the engine)")
        if resumed is not None:
            self.shared, self.per_robot = resumed
        elif config.discovery == "shared" and not config.discovery_at:
            self.shared = DiscoveryEngine(
                campus,
                factory,
                np.random.default_rng(discovery_seq),
                operator_model=config.operator_model,
                screen=screen_for(config.profile),
            )
        elif config.discovery == "per-robot":
            for i, child in enumerate(discovery_seq.spawn(config.robots)):
                name = f"robot_{i}"
                self.per_robot[name] = DiscoveryEngine(
                    campus,
                    factory,
                    np.random.default_rng(child),
                    scope=name,
                    operator_model=config.operator_model,
                    screen=screen_for(config.profile),
                )
        setup = TransportSetup(
            config=config,
            campus=campus,
            pool=pool,
            run_name=run_name,
            answer_seed=answer_seed,
            on_step=None if self.shared is None else self.shared.on_step,
            resumed=resumed is not None,
        )
        self.transport = TRANSPORT_FACTORIES[config.transport](setup)
        self.authority = PoolAuthority(pool, seed=answer_seed, backend=self.transport.backend)

    @property
    def engines(self) -> Engines:
        """The discovery engines (shared, per robot): part of a run's resume point."""
        return self.shared, self.per_robot

    def publish(self, record: FeedbackRecord) -> None:
        """Hand one feedback record to discovery (and the durable store)."""
        self.transport.publish(record)
        self.published += 1
        self._pending.append(record)
        self.records.append(record)

    def ask_discovery(self, episode: int) -> Callable[[], FeatureUpdate | None]:
        """Ask for the shared discovery step after ``episode`` now; :meth:`discover` reads its update."""
        return self.transport.ask_step(episode, self.published)

    def discover(
        self,
        episode: int,
        agents: Mapping[str, FeatureTaker],
        asked: Callable[[], FeatureUpdate | None] | None = None,
    ) -> list[MetricsRow]:
        """Run discovery after an episode (the step :meth:`ask_discovery` asked for, if given) and apply any
        feature update; returns discoveries.csv rows."""
        rows: list[MetricsRow] = []
        update = self.transport.step(episode, self.published) if asked is None else asked()
        if update is not None and update.scope == "shared":
            for agent in agents.values():
                agent.set_active_features(update.active, update.version)
            if self.shared is not None:
                rows.append(discovery_row(episode, "shared", self.shared.accepted[-1][1]))
            else:  # an external discovery service: its update says what it accepted
                rows.append({"episode": episode, "robot": "shared", **update.result})
        records, self._pending = self._pending, []
        for name, engine in self.per_robot.items():
            update = engine.on_step(episode, [r for r in records if r.robot == name])
            if update is not None:
                agents[name].set_active_features(update.active, update.version)
                rows.append(discovery_row(episode, name, engine.accepted[-1][1]))
        return rows

    def close(self) -> None:
        """Close the transport; a failure to close is logged, never raised over the run's own outcome."""
        try:
            self.transport.close()
        except Exception:  # closing must not hide what the run did (or the error that ended it)
            log.exception("error while closing the run's transport")
