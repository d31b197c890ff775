"""Tests of multicas.runtime.guard: the guard waits for an operator that comes back, then stops the run loudly."""

from __future__ import annotations

import threading

import pytest
from service_helpers import DOOR

from multicas.campus import load_campus
from multicas.errors import OperatorOutage
from multicas.messages import FeedbackQuery
from multicas.runtime.guard import OutageGuard
from operators.authority import InProcessBackend, PoolAuthority
from operators.pool import load_pool


def test_the_guard_waits_for_an_operator_that_comes_back() -> None:
    pool = load_pool("default", load_campus("small"))
    backend = InProcessBackend(pool, seed=0)
    guard = OutageGuard(pool, grace_s=5.0)
    guard.attach(PoolAuthority(pool, seed=0, backend=backend))
    query = FeedbackQuery(
        run="r", robot="robot_0", robot_index=0, episode=0, step=0, action="open", level=1, features=DOOR
    )
    for op in pool.ids:
        backend.remove(op)
    threading.Timer(0.3, backend.restore, args=(pool.ids[1],)).start()
    answer = guard.request(query)  # waits until op_cautious is back, then it answers
    assert answer.status == "ok"
    assert answer.operator == pool.ids[1]
    assert guard.outage()
    guard.grace_s = 0.2
    backend.remove(pool.ids[1])
    with pytest.raises(OperatorOutage, match="every operator"):
        guard.request(query)
