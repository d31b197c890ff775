"""Tests of multicas.transport.operator_client: ZenohBackend against the project's operator service and against
hand-made queryables, over real Zenoh peers on loopback (the ``pair`` and ``run`` fixtures of
tests/multicas/conftest.py)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.transport import keys
from multicas.transport.operator_client import ZENOH_TIMEOUT, OperatorBackend, ZenohBackend
from multicas.types import AnswerStatus
from operators.authority import InProcessBackend
from operators.pool import OperatorPool, load_pool
from operators.service import OperatorService

pytestmark = pytest.mark.zenoh

DOOR = {
    "region": "b1",
    "mechanism": "push",
    "size": "small",
    "color": "red",
    "state": "closed",
    "time_of_day": "morning",
}


@pytest.fixture(scope="module")
def pool(reference_campus: Campus) -> OperatorPool:
    return load_pool("default", reference_campus)


def query(run: str, step: int = 0, level: int = 1) -> FeedbackQuery:
    return FeedbackQuery(
        run=run, robot="robot_0", robot_index=0, episode=0, step=step, action="open", level=level, features=DOOR
    )


class FakeOperator:
    """One operator's queryable and liveliness token that answer however the test says."""

    def __init__(self, session: zenoh.Session, run: str, op: str, answer: Callable[[zenoh.Query], None]) -> None:
        self.queryable = session.declare_queryable(keys.operator_feedback(run, op), answer)
        self.token = session.liveliness().declare_token(keys.operator_alive(run, op))

    def close(self) -> None:
        self.token.undeclare()
        self.queryable.undeclare()


@pytest.fixture
def fake(pair, run) -> Iterator[Callable[[str, Callable[[zenoh.Query], None]], FakeOperator]]:
    made: list[FakeOperator] = []

    def make(op: str, answer: Callable[[zenoh.Query], None]) -> FakeOperator:
        made.append(FakeOperator(pair[0], run, op, answer))
        return made[-1]

    yield make
    for operator in made:
        operator.close()


def replying(payload: bytes) -> Callable[[zenoh.Query], None]:
    def answer(q: zenoh.Query) -> None:
        with q:
            q.reply(q.key_expr, payload)

    return answer


def refusing(reason: bytes) -> Callable[[zenoh.Query], None]:
    def answer(q: zenoh.Query) -> None:
        with q:
            q.reply_err(reason)

    return answer


def test_settings_are_checked(pair) -> None:
    _, client = pair
    for timeout in (0, -1.0, "1", None):
        with pytest.raises(ConfigError, match="timeout_s must be > 0"):
            ZenohBackend(client, "run", timeout_s=timeout)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        ZenohBackend(client, "a/b")
    with ZenohBackend(client, "run", timeout_s=2) as backend:
        assert isinstance(backend, OperatorBackend)
        assert backend.timeout_s == 2.0


def test_asking_the_operator_service_gives_its_in_process_answers_promptly(pair, run, pool) -> None:
    server, client = pair
    reference = InProcessBackend(pool, seed=3)
    with OperatorService(server, pool, run=run, seed=3) as service, ZenohBackend(client, run, timeout_s=2.0) as backend:
        assert backend.wait_alive(pool.ids, 5.0)
        assert backend.alive() == set(pool.ids)
        for step, op in enumerate(pool.ids):
            start = time.monotonic()
            answer = backend.ask(op, query(run, step=step, level=1 + step % 2))
            assert time.monotonic() - start < 1.0  # the answer, not the 2 s timeout, ends the request
            assert answer.status == AnswerStatus.OK
            assert answer.operator == op
            assert answer == reference.ask(op, query(run, step=step, level=1 + step % 2))
        assert service.good == len(pool.ids)


def test_a_late_backend_sees_the_operators_already_there_and_notices_one_leaving(pair, run, pool) -> None:
    server, client = pair
    with OperatorService(server, pool, run=run, seed=0) as service:
        with ZenohBackend(client, run) as early:
            assert early.wait_alive(pool.ids, 5.0)
        with ZenohBackend(client, run) as backend:  # liveliness history: no need to be there first
            assert backend.wait_alive(pool.ids, 5.0)
            seen = backend.alive()
            seen.clear()  # a copy
            assert backend.alive() == set(pool.ids)
            service.remove("op_paper")
            assert backend.wait_gone(["op_paper"], 5.0)
            assert backend.alive() == set(pool.ids) - {"op_paper"}
            gone = backend.ask("op_paper", query(run))
            assert gone.status == AnswerStatus.TIMEOUT  # no approval, and no wait for the timeout
            assert "no reply from operator op_paper" in gone.reason


def test_asking_many_sends_every_query_before_reading_an_answer(pair, run, fake) -> None:
    """Two operators that each take 0.3 s: asked together, the answers come in about 0.3 s, in the order
    asked, the same as asking one after the other (about 0.6 s); a key nobody serves is a timeout in its
    place."""

    def slow(op: str) -> Callable[[zenoh.Query], None]:
        def answer(q: zenoh.Query) -> None:
            time.sleep(0.3)
            with q:
                q.reply(q.key_expr, FeedbackAnswer(status=AnswerStatus.OK, signal="approve", operator=op).to_json())

        return answer

    _, client = pair
    for op in ("op_a", "op_b"):
        fake(op, slow(op))
    asks = [("op_b", query(run, step=0)), ("op_absent", query(run, step=1)), ("op_a", query(run, step=2))]
    with ZenohBackend(client, run, timeout_s=2.0) as backend:
        assert backend.wait_alive(["op_a", "op_b"], 5.0)
        start = time.monotonic()
        together = backend.ask_many(asks)
        at_once = time.monotonic() - start
        start = time.monotonic()
        one_by_one = [backend.ask(op, q) for op, q in asks]
        in_turn = time.monotonic() - start
    assert together == one_by_one
    assert [a.operator for a in together] == ["op_b", "op_absent", "op_a"]
    assert [a.status for a in together] == [AnswerStatus.OK, AnswerStatus.TIMEOUT, AnswerStatus.OK]
    assert at_once < 0.55 < in_turn


def test_waiting_for_operators_that_never_come_or_never_were_returns_in_time(pair, run) -> None:
    _, client = pair
    with ZenohBackend(client, run) as backend:
        start = time.monotonic()
        assert not backend.wait_alive(["op_nobody"], 0.2)
        assert 0.15 < time.monotonic() - start < 1.5
        assert backend.wait_gone(["op_nobody"], 5.0)  # at once
        assert backend.wait_alive([], 0.0)


def test_an_operator_that_does_not_answer_is_a_timeout_after_timeout_s(pair, run, fake) -> None:
    _, client = pair
    held: list[zenoh.Query] = []
    fake("op_silent", held.append)
    with ZenohBackend(client, run, timeout_s=0.3) as backend:
        assert backend.wait_alive(["op_silent"], 5.0)
        start = time.monotonic()
        answer = backend.ask("op_silent", query(run))
        elapsed = time.monotonic() - start
        assert 0.25 < elapsed < 2.0
        assert answer == FeedbackAnswer(
            status=AnswerStatus.TIMEOUT, operator="op_silent", reason="operator op_silent did not answer within 0.3 s"
        )
        assert answer.signal is None
    for q in held:
        q.drop()
    assert ZENOH_TIMEOUT == "Timeout"


def test_nobody_serving_the_key_is_a_timeout_at_once(pair, run) -> None:
    _, client = pair
    with ZenohBackend(client, run, timeout_s=2.0) as backend:
        start = time.monotonic()
        answer = backend.ask("op_absent", query(run))
        assert time.monotonic() - start < 1.5
        assert answer.status == AnswerStatus.TIMEOUT
        assert answer.reason == (
            f"no reply from operator op_absent (not serving {keys.operator_feedback(run, 'op_absent')})"
        )


@pytest.mark.parametrize(
    ("answer", "status", "reason"),
    [
        (
            replying(FeedbackAnswer(status=AnswerStatus.OK, signal="approve", operator="op_x").to_json()),
            AnswerStatus.OK,
            "",
        ),
        (
            replying(FeedbackAnswer(status=AnswerStatus.OK, signal="approve", operator="op_other").to_json()),
            AnswerStatus.ERROR,
            "reply names operator 'op_other', asked 'op_x'",
        ),
        (replying(b"nonsense"), AnswerStatus.ERROR, "not JSON"),
        (replying(b'{"schema": 1, "type": "feedback_query"}'), AnswerStatus.ERROR, "message type is 'feedback_query'"),
        (refusing(b"feedback_query: field 'level' is out of range"), AnswerStatus.ERROR, "field 'level' is out of"),
        (refusing(b""), AnswerStatus.ERROR, "error reply without a reason"),
    ],
    ids=["ok", "another operator", "garbage", "wrong message", "refused", "refused without reason"],
)
def test_replies_become_answers_or_errors_with_a_reason(pair, run, fake, answer, status, reason) -> None:
    _, client = pair
    fake("op_x", answer)
    with ZenohBackend(client, run, timeout_s=2.0) as backend:
        assert backend.wait_alive(["op_x"], 5.0)
        got = backend.ask("op_x", query(run))
        assert got.status == status
        assert got.operator == "op_x"
        assert reason in got.reason
        assert (got.signal == "approve") == (status == AnswerStatus.OK)


def test_a_closed_backend_stops_tracking_liveliness(pair, run) -> None:
    server, client = pair
    token = server.liveliness().declare_token(keys.operator_alive(run, "op_y"))
    backend = ZenohBackend(client, run)
    assert backend.wait_alive(["op_y"], 5.0)
    backend.close()
    backend.close()  # idempotent
    with ZenohBackend(client, run) as watcher:
        assert watcher.wait_alive(["op_y"], 5.0)
        token.undeclare()
        assert watcher.wait_gone(["op_y"], 5.0)  # a live backend sees the token go...
    assert backend.alive() == {"op_y"}  # ...the closed one no longer listens
