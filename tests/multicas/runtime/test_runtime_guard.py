"""Tests of multicas.runtime.guard: the guard waits for an operator that comes back, then stops the run loudly."""

from __future__ import annotations

import threading

import pytest
from service_helpers import DOOR

from multicas.campus import load_campus
from multicas.errors import OperatorOutage
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.runtime.guard import OutageGuard
from multicas.types import AnswerStatus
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


def door_query(robot: int, step: int, level: int = 1) -> FeedbackQuery:
    return FeedbackQuery(
        run="r", robot=f"robot_{robot}", robot_index=robot, episode=0, step=step, action="open", level=level,
        features=DOOR,
    )  # fmt: skip


def test_a_step_asked_at_once_answers_as_one_by_one_and_waits_like_it_when_an_operator_is_gone() -> None:
    pool = load_pool("default", load_campus("small"))
    steps = [[door_query(r, t, 1 + (r + t) % 2) for r in range(4)] for t in range(12)]
    one, many = OutageGuard(pool), OutageGuard(pool)
    one.attach(PoolAuthority(pool, seed=0))
    many.attach(PoolAuthority(pool, seed=0))
    assert [many.request_many(batch) for batch in steps] == [[one.request(q) for q in batch] for batch in steps]
    assert many.authority.stats() == one.authority.stats()
    backend = InProcessBackend(pool, seed=0)  # everyone gone: the batch waits for the grace period, as one would
    gone = OutageGuard(pool, grace_s=0.2)
    gone.attach(PoolAuthority(pool, seed=0, backend=backend))
    for op in pool.ids:
        backend.remove(op)
    with pytest.raises(OperatorOutage, match="every operator"):
        gone.request_many(steps[0])


class Hung(InProcessBackend):
    """Operators that are alive but never answer (every request times out)."""

    def ask(self, operator_id: str, query: FeedbackQuery) -> FeedbackAnswer:
        return FeedbackAnswer(status=AnswerStatus.TIMEOUT, operator=operator_id, reason="hung")


def test_unanswered_requests_of_a_batch_count_towards_stopping_the_run_in_order() -> None:
    pool = load_pool("default", load_campus("small"))
    guard = OutageGuard(pool, max_silent=3)
    guard.attach(PoolAuthority(pool, seed=0, backend=Hung(pool, seed=0)))
    answers = guard.request_many([door_query(0, 0), door_query(1, 0)])
    assert [a.status for a in answers] == ["timeout", "timeout"]
    assert guard.silent == 2
    with pytest.raises(
        OperatorOutage, match=r"3 feedback requests in a row got no answer \(last, episode 0 step 1: hung"
    ):
        guard.request_many([door_query(0, 1), door_query(1, 2)])  # the first of them is the third in a row
