"""Tests of operators.authority: assignment policies, the busy model, queueing, level 0 and statistics.

The pools are built by hand so every expectation can be checked on paper: operators ``a``, ``b``,
``c`` with response_steps chosen per test; a request at (episode, step) makes its operator busy for
steps ``step .. step + response_steps - 1``.
"""

from __future__ import annotations

from collections.abc import Sequence

import pytest

from multicas.campus import Campus
from multicas.errors import ConfigError
from multicas.messages import Authority, FeedbackAnswer, FeedbackQuery
from multicas.transport.operator_client import OperatorBackend
from operators.authority import InProcessBackend, PoolAuthority, answer_query, pool_ids
from operators.pool import OperatorPool, SimulatedOperator, load_pool

FEATURES = {"region": "b1", "mechanism": "push", "size": "small", "state": "closed"}


def make_pool(
    steps: Sequence[int] = (1, 1, 1), assignment: str = "round_robin", robots: Sequence[tuple[int, ...]] = ((), (), ())
) -> OperatorPool:
    ops = tuple(
        SimulatedOperator(id=name, noise=0.0, response_steps=s, robots=r)
        for name, s, r in zip("abc", steps, robots, strict=False)
    )
    return OperatorPool(operators=ops, assignment=assignment, source="test")


def query(robot: int = 0, episode: int = 0, step: int = 0, level: int = 1, action: str = "open") -> FeedbackQuery:
    return FeedbackQuery(
        run="t",
        robot=f"robot_{robot}",
        robot_index=robot,
        episode=episode,
        step=step,
        action=action,
        level=level,
        features=FEATURES,
    )


def who(answer: FeedbackAnswer) -> str:
    return answer.operator if answer.status == "ok" else answer.status


def test_implements_the_authority_protocol() -> None:
    authority = PoolAuthority(make_pool(), seed=0)
    assert isinstance(authority, Authority)
    assert isinstance(authority.backend, OperatorBackend)


def test_round_robin_rotates_in_pool_order() -> None:
    authority = PoolAuthority(make_pool(), seed=0)
    order = [who(authority.request(query(robot=0, step=t))) for t in range(6)]
    assert order == ["a", "b", "c", "a", "b", "c"]


def test_round_robin_skips_busy_operators_and_answers_busy_when_all_are() -> None:
    # a is busy for 3 steps, b and c for 1: at step 0 three robots take a, b, c; a fourth waits.
    authority = PoolAuthority(make_pool(steps=(3, 1, 1)), seed=0)
    step0 = [who(authority.request(query(robot=r, step=0))) for r in range(4)]
    assert step0 == ["a", "b", "c", "busy"]
    # step 1: a is still busy (steps 0..2), so b and c serve; the third robot waits again.
    step1 = [who(authority.request(query(robot=r, step=1))) for r in (3, 1, 2)]
    assert step1 == ["b", "c", "busy"]
    # step 3: a is free again, and it is a's turn after c.
    assert who(authority.request(query(robot=2, step=3))) == "a"


def test_response_steps_semantics() -> None:
    # response_steps = 2: busy at steps t and t + 1, free at t + 2; response_steps = 0: never busy.
    authority = PoolAuthority(make_pool(steps=(2,)), seed=0)
    assert who(authority.request(query(robot=0, step=10))) == "a"
    assert who(authority.request(query(robot=1, step=10))) == "busy"
    assert who(authority.request(query(robot=1, step=11))) == "busy"
    assert who(authority.request(query(robot=1, step=12))) == "a"
    assert authority.busy_operators(0, 13) == ["a"]
    assert authority.busy_operators(0, 14) == []
    never = PoolAuthority(make_pool(steps=(0,)), seed=0)
    assert [who(never.request(query(robot=r, step=0))) for r in range(5)] == ["a"] * 5


def test_a_new_episode_frees_everyone() -> None:
    authority = PoolAuthority(make_pool(steps=(5,)), seed=0)
    assert who(authority.request(query(episode=0, step=0))) == "a"
    assert who(authority.request(query(robot=1, episode=0, step=1))) == "busy"
    assert who(authority.request(query(robot=1, episode=1, step=1))) == "a"  # other episode: free
    assert who(authority.request(query(robot=2, episode=1, step=2))) == "busy"
    authority.reset()
    assert who(authority.request(query(robot=2, episode=1, step=2))) == "a"


def test_least_busy_picks_the_free_operator_with_fewest_assignments() -> None:
    # b and c take 0 steps (never busy); a takes 2. Ties go by pool order.
    authority = PoolAuthority(make_pool(steps=(2, 0, 0)), seed=0, policy="least_busy")
    picks = [who(authority.request(query(robot=0, step=t))) for t in range(6)]
    # t0: all 0 -> a; t1: a busy, b/c 0 -> b; t2: a(1) b(1) c(0) -> c; t3: all 1, a free -> a;
    # t4: a busy, b(1) c(1) -> b; t5: a(2) b(2) c(1) -> c.
    assert picks == ["a", "b", "c", "a", "b", "c"]
    assert authority.stats()["a"]["assigned"] == 2


def test_fixed_uses_only_the_robots_operator() -> None:
    pool = make_pool(steps=(2, 1, 1), assignment="fixed", robots=((0, 1), (2,), ()))
    authority = PoolAuthority(pool, seed=0)
    assert authority.policy == "fixed"
    assert who(authority.request(query(robot=0, step=0))) == "a"
    assert who(authority.request(query(robot=1, step=0))) == "busy"  # a is busy, b and c are free
    assert who(authority.request(query(robot=2, step=0))) == "b"
    assert who(authority.request(query(robot=5, step=0))) == "c"  # unlisted: robot % 3 = 2 -> c
    assert who(authority.request(query(robot=1, step=2))) == "a"
    stats = authority.stats()
    assert stats["a"]["busy_refusals"] == 1
    assert stats["a"]["wait_steps"] == 1


def test_fixed_falls_back_when_the_operator_is_gone() -> None:
    pool = make_pool(assignment="fixed", robots=((0,), (), ()))
    backend = InProcessBackend(pool, seed=0)
    authority = PoolAuthority(pool, seed=0, backend=backend)
    backend.remove("a")
    assert who(authority.request(query(robot=0, step=0))) == "b"
    assert who(authority.request(query(robot=0, step=1))) == "c"
    backend.restore("a")
    assert who(authority.request(query(robot=0, step=2))) == "a"


def test_absent_operators_are_never_assigned() -> None:
    pool = make_pool()
    backend = InProcessBackend(pool, seed=0)
    authority = PoolAuthority(pool, seed=0, backend=backend)
    backend.remove("b")
    assert [who(authority.request(query(step=t))) for t in range(4)] == ["a", "c", "a", "c"]
    for op in ("a", "c"):
        backend.remove(op)
    answer = authority.request(query(step=9))
    assert answer.status == "timeout"  # nobody left: no approval, not an endless wait
    assert "no operator" in answer.reason


def test_level_zero_occupies_the_operator_and_has_no_signal() -> None:
    authority = PoolAuthority(make_pool(steps=(1,)), seed=0)
    answer = authority.request(query(level=0, step=0))
    assert answer == FeedbackAnswer(status="ok", signal=None, operator="a")
    assert who(authority.request(query(robot=1, level=1, step=0))) == "busy"
    assert authority.stats()["a"]["answered"] == 1


def test_wait_steps_count_consecutive_refusals_until_served() -> None:
    authority = PoolAuthority(make_pool(steps=(4,)), seed=0)
    authority.request(query(robot=0, step=0))
    for t in (1, 2, 3):
        assert authority.request(query(robot=1, step=t)).status == "busy"
    assert who(authority.request(query(robot=1, step=4))) == "a"
    stats = authority.stats()["a"]
    assert stats == {"assigned": 2, "answered": 2, "busy_refusals": 3, "timeouts": 0, "errors": 0, "wait_steps": 3}


def test_answers_are_the_operators_counter_based_answers() -> None:
    pool = make_pool()
    noisy = OperatorPool(
        operators=tuple(
            SimulatedOperator(id=op.id, noise=0.5, response_steps=op.response_steps) for op in pool.operators
        ),
        source="noisy",
    )
    authority = PoolAuthority(noisy, seed=7)
    for t in range(30):
        q = query(robot=t % 4, step=t, level=1 + t % 2)
        answer = authority.request(q)
        expected = noisy.get(answer.operator).answer_for(
            seed=7,
            robot=q.robot_index,
            episode=q.episode,
            step=q.step,
            action=q.action,
            level=q.level,
            features=q.features,
        )
        assert answer.signal == expected.value


def test_deterministic_given_the_order_of_requests(reference_campus: Campus) -> None:
    pool = load_pool("default", reference_campus)
    queries = [query(robot=t % 4, step=t // 3, level=1 + t % 2) for t in range(60)]
    runs = []
    for _ in range(2):
        authority = PoolAuthority(pool, seed=3)
        runs.append(([authority.request(q) for q in queries], authority.stats()))
    assert runs[0] == runs[1]
    statuses = {a.status for a in runs[0][0]}
    assert statuses == {"ok", "busy"}  # op_cautious takes 2 steps: four robots a step must queue


def test_answer_query_rejects_negative_counters() -> None:
    op = SimulatedOperator(id="a")
    answer = InProcessBackend(make_pool(), seed=0).ask("a", query(robot=0, step=-1))
    assert answer.status == "error"
    assert "must be >= 0" in answer.reason
    assert answer_query(op, query(level=2), seed=0).signal in {"none", "override"}


def test_bad_configuration() -> None:
    with pytest.raises(ConfigError, match="unknown policy"):
        PoolAuthority(make_pool(), seed=0, policy="lottery")
    with pytest.raises(ConfigError, match="seed"):
        InProcessBackend(make_pool(), seed=-1)
    with pytest.raises(ConfigError, match="unknown operator 'zz'"):
        pool_ids(make_pool(), ["a", "zz"])
    assert pool_ids(make_pool(), ["c", "a"]) == ["a", "c"]


class OneByOne:
    """A backend without ``ask_many``: the pool falls back to asking one operator after another."""

    def __init__(self, backend: InProcessBackend) -> None:
        self.backend, self.asked = backend, 0

    def ask(self, operator_id: str, query: FeedbackQuery) -> FeedbackAnswer:
        self.asked += 1
        return self.backend.ask(operator_id, query)

    def alive(self) -> set[str]:
        return self.backend.alive()


@pytest.mark.parametrize("assignment", ["round_robin", "least_busy", "fixed"])
def test_requesting_many_at_once_equals_requesting_them_one_by_one(reference_campus: Campus, assignment: str) -> None:
    """Batches of a step's queries (four robots, some asking at level 0 or twice) give the same answers, busy
    refusals, waits and statistics as the same queries requested in order; over a backend with or without
    ``ask_many``."""
    pool = load_pool("default", reference_campus)
    pool = OperatorPool(operators=pool.operators, assignment=assignment, source=pool.source)
    steps = [[query(robot=r, step=t, level=(r + t) % 3) for r in range(4) if (r * 7 + t) % 5] for t in range(40)]
    one = PoolAuthority(pool, seed=3)
    expected = [[one.request(q) for q in batch] for batch in steps]
    for backend in (None, OneByOne(InProcessBackend(pool, seed=3))):
        many = PoolAuthority(pool, seed=3, backend=backend)
        assert [many.request_many(batch) for batch in steps] == expected
        assert many.stats() == one.stats()
    statuses = {a.status for batch in expected for a in batch}
    assert {"ok", "busy"} <= statuses  # the busy model is exercised, not only answers
