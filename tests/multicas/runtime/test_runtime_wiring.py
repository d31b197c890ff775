"""Tests of multicas.runtime.wiring: who answers, who discovers for whom, and how records get there (in memory)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from multicas.agent import CASAgent
from multicas.campus import Campus, load_campus
from multicas.domain import build_domain, complete_features
from multicas.feedback import CountsProfile, FeedbackRecord
from multicas.runtime.config import RunConfig
from multicas.runtime.transports import MemoryTransport
from multicas.runtime.wiring import Wiring
from multicas.types import ACTION_INDEX, signal_for
from operators.authority import PoolAuthority
from operators.pool import OperatorPool, load_pool


@pytest.fixture(scope="module")
def campus() -> Campus:
    return load_campus("small")


@pytest.fixture(scope="module")
def pool(campus: Campus) -> OperatorPool:
    return load_pool("paper", campus)


def wiring(campus: Campus, pool: OperatorPool, discovery: str, robots: int = 2) -> Wiring:
    config = RunConfig(
        campus="small", pool="paper", robots=robots, discovery=discovery, profile="counts", transport="memory"
    )
    return Wiring(config, campus, pool, "wired", 7, np.random.SeedSequence(3))


def agents(campus: Campus, n: int = 2) -> dict[str, CASAgent]:
    return {
        f"robot_{i}": CASAgent(f"robot_{i}", i, campus, profile_factory=CountsProfile, rng=np.random.default_rng(i))
        for i in range(n)
    }


def door_answers(campus: Campus, pool: OperatorPool, robot: str, n: int, seed: int) -> list[FeedbackRecord]:
    """The paper operator's answers at random doors (what it decides by, mechanism and size, is not active yet)."""
    rng = np.random.default_rng(seed)
    operator = pool.operators[0]
    domain = build_domain(campus, complete_features(campus))
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX["open"])
    out = []
    for step in range(n):
        features = domain.features(int(rng.choice(states)))
        level = int(rng.integers(1, 3))
        yes = operator.answer("open", level, features, rng).is_yes
        out.append(
            FeedbackRecord(
                record_id=f"{robot}-{seed}-{step}",
                robot=robot,
                operator=operator.id,
                episode=0,
                step=step,
                action="open",
                level=level,
                signal=signal_for(level, yes).value,
                features=features,
            )
        )
    return out


def test_shared_discovery_feeds_one_engine_and_updates_every_robot(campus: Campus, pool: OperatorPool) -> None:
    wired = wiring(campus, pool, "shared")
    robots = agents(campus)
    try:
        assert wired.shared is not None
        assert wired.per_robot == {}
        assert wired.engines == (wired.shared, {})
        assert isinstance(wired.transport, MemoryTransport)
        assert isinstance(wired.authority, PoolAuthority)
        records = door_answers(campus, pool, "robot_0", 800, 0) + door_answers(campus, pool, "robot_1", 800, 1)
        for r in records:
            wired.publish(r)
        assert wired.published == 1600
        assert wired.records == records
        rows = wired.discover(0, robots)
        assert len(rows) == 1
        assert rows[0]["robot"] == "shared"
        assert rows[0]["episode"] == 0
        assert set(str(rows[0]["features"]).split("+")) == {"size", "mechanism"}
        assert rows[0]["explains"] == "all=op_paper"
        for robot in robots.values():  # every robot gets the shared update
            assert robot.feature_version == 1
            assert set(robot.active["door"]) >= {"size", "mechanism"}
        assert len(wired.shared.log) == 1600
        assert wired.discover(1, robots) == []  # no new records: nothing new
    finally:
        wired.close()


def test_per_robot_discovery_learns_from_each_robots_own_records(campus: Campus, pool: OperatorPool) -> None:
    wired = wiring(campus, pool, "per-robot")
    robots = agents(campus)
    try:
        assert wired.shared is None
        assert sorted(wired.per_robot) == ["robot_0", "robot_1"]
        assert [e.scope for e in wired.per_robot.values()] == ["robot_0", "robot_1"]
        for r in door_answers(campus, pool, "robot_0", 1500, 2):  # only robot_0 asks
            wired.publish(r)
        rows = wired.discover(0, robots)
        assert [row["robot"] for row in rows] == ["robot_0"]
        assert robots["robot_0"].feature_version == 1
        assert robots["robot_1"].feature_version == 0  # learns nothing from robot_0's answers
        assert len(wired.per_robot["robot_0"].log) == 1500
        assert len(wired.per_robot["robot_1"].log) == 0
    finally:
        wired.close()


def test_without_discovery_records_still_flow_and_nothing_is_discovered(campus: Campus, pool: OperatorPool) -> None:
    wired = wiring(campus, pool, "off")
    robots = agents(campus)
    try:
        assert wired.engines == (None, {})
        for r in door_answers(campus, pool, "robot_1", 1500, 3):
            wired.publish(r)
        assert wired.discover(0, robots) == []
        assert all(robot.feature_version == 0 for robot in robots.values())
        assert wired.published == 1500
    finally:
        wired.close()


def test_resumed_engines_are_used_and_the_published_count_carried_on(campus: Campus, pool: OperatorPool) -> None:
    first = wiring(campus, pool, "shared")
    engines = first.engines
    first.close()
    config = RunConfig(campus="small", pool="paper", robots=2, discovery="shared", profile="counts", transport="memory")
    again = Wiring(config, campus, pool, "wired", 7, np.random.SeedSequence(3), resumed=engines, published=120)
    try:
        assert again.shared is engines[0]
        assert again.published == 120
        again.publish(door_answers(campus, pool, "robot_0", 1, 4)[0])
        assert again.published == 121
        assert len(again.records) == 1  # the records this process published
    finally:
        again.close()


def test_a_failing_close_is_logged_not_raised(
    campus: Campus, pool: OperatorPool, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    wired = wiring(campus, pool, "off")

    def broken() -> None:
        raise OSError("the disk went away")

    monkeypatch.setattr(wired.transport, "close", broken)
    with caplog.at_level(logging.ERROR, logger="multicas.runtime.wiring"):
        wired.close()
    assert "error while closing the run's transport" in caplog.text
    assert "the disk went away" in caplog.text
