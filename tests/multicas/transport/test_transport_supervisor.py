"""Tests of multicas.transport.supervisor: failing workers are restarted and counted, or the service gives up."""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable

import pytest

from multicas.transport.config import wait_until
from multicas.transport.supervisor import Supervisor


def failing(times: int, error: Exception | None = None) -> tuple[Callable[[], None], list[float]]:
    """A loop that raises ``times`` times (noting when it ran) and then returns."""
    runs: list[float] = []

    def loop() -> None:
        runs.append(time.monotonic())
        if len(runs) <= times:
            raise error or RuntimeError(f"failure {len(runs)}")

    return loop, runs


def test_a_worker_that_returns_is_finished_not_restarted() -> None:
    supervisor = Supervisor("svc")
    loop, runs = failing(0)
    thread = supervisor.start("writer", loop)
    assert thread.name == "svc-writer"
    assert thread.daemon
    supervisor.join(5.0)
    assert len(runs) == 1
    assert supervisor.restarts() == 0
    assert supervisor.workers() == {"writer": {"alive": False, "restarts": 0}}
    assert supervisor.healthy


def test_a_worker_that_raises_is_restarted_after_a_growing_back_off_and_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    supervisor = Supervisor("svc", max_restarts=5)
    loop, runs = failing(3)
    with caplog.at_level(logging.ERROR, logger="multicas.transport.supervisor"):
        supervisor.start("writer", loop)
        supervisor.join(5.0)
    assert len(runs) == 4  # three failures, then a run that finished
    gaps = [b - a for a, b in itertools.pairwise(runs)]
    assert gaps[0] >= 0.045
    assert gaps[1] >= 0.095
    assert gaps[2] >= 0.195  # 0.05 s, doubling
    assert supervisor.restarts() == 3
    assert supervisor.workers() == {"writer": {"alive": False, "restarts": 3}}
    assert supervisor.healthy
    assert supervisor.fatal is None
    messages = [r.getMessage() for r in caplog.records]
    assert messages == [f"svc writer failed (restart {i}): RuntimeError: failure {i}" for i in (1, 2, 3)]


def test_a_worker_that_keeps_failing_makes_the_supervisor_give_up_once_with_its_reason() -> None:
    reasons: list[str] = []
    supervisor = Supervisor("discovery-run", max_restarts=2, window_s=60.0, on_fatal=reasons.append)
    loop, runs = failing(100, OSError("disk I/O error"))
    supervisor.start("writer", loop)
    supervisor.join(5.0)
    assert len(runs) == 3  # max_restarts restarts, then it gives up
    expected = "discovery-run writer failed 3 times within 60 s, last: OSError: disk I/O error"
    assert reasons == [expected]
    assert supervisor.fatal == expected
    assert not supervisor.healthy
    assert supervisor.restarts() == 3
    assert supervisor.workers() == {"writer": {"alive": False, "restarts": 3}}


def test_failures_outside_the_window_do_not_add_up() -> None:
    reasons: list[str] = []
    supervisor = Supervisor("svc", max_restarts=1, window_s=0.01, on_fatal=reasons.append)  # back-off > window
    loop, runs = failing(3)
    supervisor.start("step", loop)
    supervisor.join(5.0)
    assert len(runs) == 4
    assert supervisor.restarts() == 3
    assert supervisor.healthy
    assert reasons == []


def test_max_restarts_zero_gives_up_at_the_first_failure_and_only_once_for_many_workers() -> None:
    reasons: list[str] = []
    supervisor = Supervisor("svc", max_restarts=0, on_fatal=reasons.append)
    loops = {name: failing(100)[0] for name in ("a", "b", "c")}
    for name, loop in loops.items():
        supervisor.start(name, loop)
    supervisor.join(5.0)
    assert len(reasons) == 1  # on_fatal is called once, by whichever worker gave up first
    assert supervisor.fatal == reasons[0]
    assert "failed 1 times within 60 s, last: RuntimeError: failure 1" in reasons[0]
    assert supervisor.workers() == {n: {"alive": False, "restarts": 1} for n in loops}
    assert supervisor.restarts() == 3


def test_workers_report_each_one_alive_or_not_with_its_restarts() -> None:
    release = threading.Event()
    supervisor = Supervisor("svc")
    supervisor.start("steady", lambda: release.wait(10.0) and None)
    supervisor.start("flaky", failing(1)[0])
    assert wait_until(lambda: supervisor.workers()["flaky"]["alive"] is False, 5.0)
    assert supervisor.workers() == {"steady": {"alive": True, "restarts": 0}, "flaky": {"alive": False, "restarts": 1}}
    assert supervisor.restarts() == 1
    release.set()
    supervisor.join(5.0)
    assert supervisor.workers()["steady"]["alive"] is False


def test_declare_fatal_gives_up_from_outside_and_keeps_the_first_reason() -> None:
    reasons: list[str] = []
    supervisor = Supervisor("svc", on_fatal=reasons.append)
    supervisor.declare_fatal("the store is unusable")
    supervisor.declare_fatal("something else")
    assert supervisor.fatal == "the store is unusable"
    assert reasons == ["the store is unusable"]
    assert not supervisor.healthy
    assert supervisor.workers() == {}
    assert supervisor.restarts() == 0


def test_after_stopping_a_failure_ends_its_worker_and_a_back_off_is_cut_short() -> None:
    reasons: list[str] = []
    supervisor = Supervisor("svc", max_restarts=100, on_fatal=reasons.append)
    failed = threading.Event()

    def loop() -> None:
        failed.set()
        raise RuntimeError("while closing")

    supervisor.start("writer", loop)
    assert failed.wait(5.0)
    supervisor.stopping()
    start = time.monotonic()
    supervisor.join(5.0)
    assert time.monotonic() - start < 1.0
    assert supervisor.workers()["writer"]["alive"] is False
    assert supervisor.restarts() <= 2  # the failure seen before stopping, at most one more
    assert supervisor.healthy  # failing while stopping is no reason to give up
    assert reasons == []


def test_join_waits_only_for_the_named_workers_and_at_most_the_timeout() -> None:
    release = threading.Event()
    supervisor = Supervisor("svc")
    supervisor.start("slow", lambda: release.wait(10.0) and None)
    supervisor.start("quick", lambda: None)
    start = time.monotonic()
    supervisor.join(5.0, names=("quick",))
    assert time.monotonic() - start < 1.0
    assert supervisor.workers()["quick"]["alive"] is False
    start = time.monotonic()
    supervisor.join(0.2)
    assert 0.15 < time.monotonic() - start < 1.0  # the slow one is still running: join gave up at its timeout
    assert supervisor.workers()["slow"]["alive"] is True
    release.set()
    supervisor.join(5.0)
    assert supervisor.workers()["slow"]["alive"] is False


def test_a_worker_may_join_its_own_supervisor() -> None:
    supervisor = Supervisor("svc")
    done = threading.Event()

    def loop() -> None:
        supervisor.join(5.0)  # skips its own thread instead of waiting for itself
        done.set()

    supervisor.start("closer", loop)
    assert done.wait(2.0)
    supervisor.join(5.0)
