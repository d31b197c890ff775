"""The operator pool as an authority: assignment policy, busy operators, queueing, per-operator stats.

:class:`PoolAuthority` implements :class:`multicas.messages.Authority` for a pool file. It decides *who*
answers; a backend decides *how* the question reaches them (:class:`InProcessBackend` calls the
simulated operator directly, :class:`multicas.transport.ZenohBackend` asks the operator service over
Zenoh). Both give identical answers, because an answer's randomness is keyed on (seed, operator,
robot, episode, step) (:func:`answer_query`).

Busy model, on the env clock: an operator assigned at (episode, step) is busy for the steps
``step .. step + response_steps - 1`` of that episode (``response_steps = 0``: never busy). If every
assignable operator is busy the answer is ``busy``: the robot waits that step (costed by the env) and
asks again the next step. A new episode (or :meth:`PoolAuthority.reset`) frees everyone.

Policies (the pool file's ``[pool] assignment``, or ``policy=``):

* ``round_robin`` - rotate over the pool in file order, skipping busy or absent operators;
* ``least_busy`` - the free operator with the fewest assignments so far (ties: pool order);
* ``fixed`` - ``pool.fixed_operator(robot)`` only; if it is busy the robot waits. If that operator
  is gone (its liveliness token disappeared), the robot falls back to round robin over the others.

Only operators in ``backend.alive()`` are assigned. With nobody alive the answer is ``timeout``
("no operator available", i.e. no approval) rather than ``busy``, so a robot never waits forever.
Level 0 queries go to the assigned operator too (the human performs the action, which occupies
them) and are answered ``ok`` with signal None.

Decisions are deterministic given the order of requests (and of changes to ``alive()``).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

from multicas.errors import ConfigError, TransportError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.transport.operator_client import OperatorBackend
from multicas.types import AnswerStatus
from operators.pool import ASSIGNMENTS, OperatorPool, SimulatedOperator


def answer_query(operator: SimulatedOperator, query: FeedbackQuery, seed: int) -> FeedbackAnswer:
    """The operator's answer to ``query`` (counter-based: keyed on seed, operator, robot, episode, step).

    Raises:
        TransportError: a counter (robot_index, episode, step) or the seed is negative.
    """
    if min(seed, query.robot_index, query.episode, query.step) < 0:
        raise TransportError("feedback_query: robot_index, episode and step must be >= 0")
    if query.level == 0:
        return FeedbackAnswer(status=AnswerStatus.OK, signal=None, operator=operator.id)
    signal = operator.answer_for(
        seed=seed,
        robot=query.robot_index,
        episode=query.episode,
        step=query.step,
        action=query.action,
        level=query.level,
        features=query.features,
    )
    return FeedbackAnswer(status=AnswerStatus.OK, signal=signal.value, operator=operator.id)


class InProcessBackend:
    """Answer with the simulated operators directly (the embedded default and the reference for Zenoh).

    Args:
        pool: the operator pool.
        seed: the root seed of the answers' randomness.
    """

    def __init__(self, pool: OperatorPool, seed: int) -> None:
        if not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"InProcessBackend: seed must be an integer >= 0, got {seed!r}")
        self.pool = pool
        self.seed = seed
        self._removed: set[str] = set()
        self._lock = threading.Lock()

    def ask(self, operator_id: str, query: FeedbackQuery) -> FeedbackAnswer:
        """The operator's answer; an absent operator gives ``timeout``."""
        if operator_id not in self.alive():
            gone = f"operator {operator_id} is gone"
            return FeedbackAnswer(status=AnswerStatus.TIMEOUT, operator=operator_id, reason=gone)
        try:
            return answer_query(self.pool.get(operator_id), query, self.seed)
        except TransportError as err:
            return FeedbackAnswer(status=AnswerStatus.ERROR, operator=operator_id, reason=str(err))

    def alive(self) -> set[str]:
        """Every operator of the pool that was not removed."""
        with self._lock:
            return set(self.pool.ids) - self._removed

    def remove(self, operator_id: str) -> None:
        """Simulate an operator leaving."""
        self.pool.get(operator_id)
        with self._lock:
            self._removed.add(operator_id)

    def restore(self, operator_id: str) -> None:
        """Simulate an operator coming back."""
        self.pool.get(operator_id)
        with self._lock:
            self._removed.discard(operator_id)


@dataclass(slots=True)
class OperatorStats:
    """Per-operator counters for the summary table.

    Attributes:
        assigned: requests routed to this operator.
        answered: ``ok`` answers (level 0 included).
        busy_refusals: requests refused with ``busy`` while waiting for this operator (the one
            that frees up first, or the fixed operator).
        timeouts: requests with no answer in time.
        errors: requests that failed otherwise (rejected query, malformed reply).
        wait_steps: steps robots waited (``busy`` refusals in a row) before this operator took them.
    """

    assigned: int = 0
    answered: int = 0
    busy_refusals: int = 0
    timeouts: int = 0
    errors: int = 0
    wait_steps: int = 0


class PoolAuthority:
    """Dispatch feedback queries over an operator pool (see the module docstring).

    Args:
        pool: the operator pool.
        seed: root seed; used for the default :class:`InProcessBackend` when ``backend`` is None.
        backend: how operators are reached (default: in process).
        policy: override the pool file's assignment policy.

    Raises:
        ConfigError: unknown policy.
    """

    def __init__(
        self, pool: OperatorPool, *, seed: int, backend: OperatorBackend | None = None, policy: str | None = None
    ) -> None:
        self.pool = pool
        self.seed = seed
        self.policy = pool.assignment if policy is None else policy
        if self.policy not in ASSIGNMENTS:
            raise ConfigError(f"PoolAuthority: unknown policy {self.policy!r} (allowed: {', '.join(ASSIGNMENTS)})")
        self.backend: OperatorBackend = backend if backend is not None else InProcessBackend(pool, seed)
        self._index = {op.id: i for i, op in enumerate(pool.operators)}
        self._stats = {op.id: OperatorStats() for op in pool.operators}
        self._busy: dict[str, tuple[int, int]] = {}  # operator -> (episode, first free step)
        self._waiting: dict[str, tuple[int, int]] = {}  # robot -> (episode, busy refusals in a row)
        self._next = 0
        self._lock = threading.Lock()

    # --- the Authority protocol ----------------------------------------------------------------
    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        """Assign ``query`` to an operator and return their answer (or ``busy`` / ``timeout``)."""
        return self.request_many([query])[0]

    def request_many(self, queries: Sequence[FeedbackQuery]) -> list[FeedbackAnswer]:
        """:meth:`request` of each query, in order, with the operators asked all at once (``ask_many`` of a
        backend that has it): the same assignments, busy refusals and statistics, and the same answers
        (they are counter-based: keyed on the query, not on when it is asked)."""
        with self._lock:
            decisions = [self._assign(query) for query in queries]
        asks = [(d.id, q) for d, q in zip(decisions, queries, strict=True) if not isinstance(d, FeedbackAnswer)]
        many = getattr(self.backend, "ask_many", None)
        answered = iter(many(asks) if many is not None else [self.backend.ask(op, q) for op, q in asks])
        answers = []
        for decision in decisions:
            if isinstance(decision, FeedbackAnswer):
                answers.append(decision)
                continue
            answer = next(answered)
            self._count(decision.id, answer)
            answers.append(answer)
        return answers

    def _count(self, operator_id: str, answer: FeedbackAnswer) -> None:
        with self._lock:
            stats = self._stats[operator_id]
            if answer.status is AnswerStatus.OK:
                stats.answered += 1
            elif answer.status is AnswerStatus.TIMEOUT:
                stats.timeouts += 1
            else:
                stats.errors += 1

    def reset(self) -> None:
        """A new episode: nobody is busy, nobody is waiting (statistics and rotation are kept)."""
        with self._lock:
            self._busy.clear()
            self._waiting.clear()

    # --- decisions -----------------------------------------------------------------------------
    def _is_busy(self, operator: SimulatedOperator, episode: int, step: int) -> bool:
        busy = self._busy.get(operator.id)
        return busy is not None and busy[0] == episode and step < busy[1]

    def _free_at(self, operator: SimulatedOperator, episode: int, step: int) -> int:
        busy = self._busy.get(operator.id)
        return busy[1] if busy is not None and busy[0] == episode and step < busy[1] else step

    def _round_robin(self, candidates: list[SimulatedOperator], episode: int, step: int) -> SimulatedOperator | None:
        n = len(self.pool.operators)
        allowed = {op.id for op in candidates}
        for offset in range(n):
            op = self.pool.operators[(self._next + offset) % n]
            if op.id in allowed and not self._is_busy(op, episode, step):
                return op
        return None

    def _assign(self, query: FeedbackQuery) -> SimulatedOperator | FeedbackAnswer:
        episode, step = query.episode, query.step
        alive = self.backend.alive()
        candidates = [op for op in self.pool.operators if op.id in alive]
        if not candidates:
            return FeedbackAnswer(status=AnswerStatus.TIMEOUT, reason="no operator is available")
        chosen: SimulatedOperator | None
        waits_for: SimulatedOperator
        rotate = False
        if self.policy == "fixed" and self.pool.fixed_operator(query.robot_index).id in alive:
            fixed = self.pool.fixed_operator(query.robot_index)
            chosen = None if self._is_busy(fixed, episode, step) else fixed
            waits_for = fixed
        elif self.policy == "least_busy":
            free = [op for op in candidates if not self._is_busy(op, episode, step)]
            chosen = min(free, key=lambda op: (self._stats[op.id].assigned, self._index[op.id]), default=None)
            waits_for = min(candidates, key=lambda op: (self._free_at(op, episode, step), self._index[op.id]))
        else:  # round_robin, and fixed whose operator is gone
            chosen = self._round_robin(candidates, episode, step)
            rotate = True
            waits_for = min(candidates, key=lambda op: (self._free_at(op, episode, step), self._index[op.id]))
        if chosen is None:
            self._stats[waits_for.id].busy_refusals += 1
            prev_episode, count = self._waiting.get(query.robot, (episode, 0))
            self._waiting[query.robot] = (episode, count + 1 if prev_episode == episode else 1)
            reason = f"every operator is busy (waiting for {waits_for.id})"
            return FeedbackAnswer(status=AnswerStatus.BUSY, operator=waits_for.id, reason=reason)
        if rotate:
            self._next = (self._index[chosen.id] + 1) % len(self.pool.operators)
        stats = self._stats[chosen.id]
        stats.assigned += 1
        wait_episode, waited = self._waiting.pop(query.robot, (episode, 0))
        if wait_episode == episode:
            stats.wait_steps += waited
        if chosen.response_steps > 0:
            self._busy[chosen.id] = (episode, step + chosen.response_steps)
        return chosen

    # --- state between episodes -----------------------------------------------------------------
    def snapshot(self) -> dict[str, object]:
        """The state that outlives an episode (rotation and counters), for a run's resume point."""
        with self._lock:
            return {"next": self._next, "stats": {op_id: asdict(s) for op_id, s in self._stats.items()}}

    def restore(self, state: dict[str, object]) -> None:
        """Put back a :meth:`snapshot` (nobody is busy or waiting, as at the start of an episode).

        Raises:
            ConfigError: the snapshot is of another pool.
        """
        stats, rotation = state.get("stats"), state.get("next")
        if not isinstance(stats, dict) or set(stats) != set(self._stats) or not isinstance(rotation, int):
            raise ConfigError(f"{self.pool.source}: the saved assignment state is of another pool")
        with self._lock:
            self._next = rotation
            self._stats = {op_id: OperatorStats(**stats[op_id]) for op_id in self._stats}
            self._busy.clear()
            self._waiting.clear()

    # --- reporting -----------------------------------------------------------------------------
    def stats(self) -> dict[str, dict[str, int]]:
        """Per-operator counters (see :class:`OperatorStats`), in pool order."""
        with self._lock:
            return {op_id: asdict(s) for op_id, s in self._stats.items()}

    def busy_operators(self, episode: int, step: int) -> list[str]:
        """Operators busy at (episode, step)."""
        with self._lock:
            return [op.id for op in self.pool.operators if self._is_busy(op, episode, step)]

    def assignable(self) -> list[str]:
        """Operators that may be assigned now (alive), in pool order."""
        alive = self.backend.alive()
        return [op.id for op in self.pool.operators if op.id in alive]


def pool_ids(pool: OperatorPool, only: Iterable[str] | None) -> list[str]:
    """``only`` checked against the pool (all ids if None), in pool order.

    Raises:
        ConfigError: an id is not in the pool.
    """
    if only is None:
        return list(pool.ids)
    wanted = list(dict.fromkeys(only))
    unknown = [op for op in wanted if op not in pool.ids]
    if unknown:
        raise ConfigError(f"{pool.source}: unknown operator {unknown[0]!r} (pool: {', '.join(pool.ids)})")
    return [op for op in pool.ids if op in wanted]
