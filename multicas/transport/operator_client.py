"""The client side of the operator service: ask one operator over Zenoh, and track who is alive.

:class:`OperatorBackend` is what an operator pool dispatcher (``operators.authority.PoolAuthority``)
needs from a transport: ``ask(operator_id, query)`` and ``alive()``. :class:`ZenohBackend` implements
it with one ``get`` per request on the operator's own key (a shared key would return
one reply only) and a liveliness subscriber with history on every operator's token.

A request never hangs: every ``get`` carries ``timeout_s``, and a missing, late or malformed answer
becomes a :class:`~multicas.messages.FeedbackAnswer` with status ``timeout`` (no reply in time; it
counts as no approval) or ``error`` (the operator rejected the query or sent garbage), with a reason.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Sequence
from typing import Protocol, runtime_checkable

import zenoh

from multicas.errors import ConfigError, TransportError
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.transport import keys
from multicas.types import AnswerStatus

log = logging.getLogger(__name__)

#: The error payload Zenoh itself sends when a query times out.
ZENOH_TIMEOUT = "Timeout"


@runtime_checkable
class OperatorBackend(Protocol):
    """How a dispatcher reaches individual operators."""

    def ask(self, operator_id: str, query: FeedbackQuery) -> FeedbackAnswer:
        """The answer of ``operator_id`` to ``query`` (never raises for transport failures)."""
        ...

    def alive(self) -> set[str]:
        """The operators that can be assigned right now."""
        ...


class ZenohBackend:
    """Ask operators served by :class:`operators.service.OperatorService` over a Zenoh session.

    Args:
        session: an open Zenoh session (not closed by this object).
        run: the run id (part of every key).
        timeout_s: how long one request may take before it counts as no answer.

    Raises:
        ConfigError: invalid run id or timeout.
    """

    def __init__(self, session: zenoh.Session, run: str, timeout_s: float = 1.0) -> None:
        if not (isinstance(timeout_s, int | float) and timeout_s > 0):
            raise ConfigError(f"ZenohBackend: timeout_s must be > 0, got {timeout_s!r}")
        self.run = keys.validate_id(run, "run")
        self.timeout_s = float(timeout_s)
        self._session = session
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._closed = False
        try:
            self._subscriber = session.liveliness().declare_subscriber(
                keys.operators_alive_all(run), self._on_liveliness, history=True
            )
        except zenoh.ZError as err:
            raise TransportError(f"cannot subscribe to operator liveliness: {err}") from err

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        operator = keys.operator_from_alive(self.run, str(sample.key_expr))
        if operator is None:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(operator)
                log.debug("operator %s is alive", operator)
            else:
                self._alive.discard(operator)
                log.info("operator %s went away", operator)
            self._cond.notify_all()

    def alive(self) -> set[str]:
        """Operators whose liveliness token is currently seen."""
        with self._cond:
            return set(self._alive)

    def wait_alive(self, operators: Iterable[str], timeout_s: float = 5.0) -> bool:
        """Wait until every operator in ``operators`` is alive; returns whether they are."""
        wanted = set(operators)
        with self._cond:
            return self._cond.wait_for(lambda: wanted <= self._alive, timeout=timeout_s)

    def wait_gone(self, operators: Iterable[str], timeout_s: float = 5.0) -> bool:
        """Wait until no operator in ``operators`` is alive; returns whether none is."""
        unwanted = set(operators)
        with self._cond:
            return self._cond.wait_for(lambda: not (unwanted & self._alive), timeout=timeout_s)

    def ask(self, operator_id: str, query: FeedbackQuery) -> FeedbackAnswer:
        """Send ``query`` to one operator and wait at most ``timeout_s`` for its answer."""
        return self._answer(operator_id, self._send(operator_id, query))

    def ask_many(self, asks: Sequence[tuple[str, FeedbackQuery]]) -> list[FeedbackAnswer]:
        """:meth:`ask` of each (operator, query), in order, the queries all sent before any answer is read:
        a step's questions take as long as the slowest answer, not as long as all of them."""
        sent = [(operator_id, self._send(operator_id, query)) for operator_id, query in asks]
        return [self._answer(operator_id, replies) for operator_id, replies in sent]

    def _send(self, operator_id: str, query: FeedbackQuery) -> zenoh.Handler[zenoh.Reply] | FeedbackAnswer:
        """The replies of ``query``'s get (or the error answer when it could not be sent)."""
        key = keys.operator_feedback(self.run, operator_id)
        try:
            return self._session.get(
                key, payload=query.to_json(), encoding=zenoh.Encoding.APPLICATION_JSON, timeout=self.timeout_s
            )
        except zenoh.ZError as err:
            return FeedbackAnswer(status=AnswerStatus.ERROR, operator=operator_id, reason=f"get on {key} failed: {err}")

    def _answer(self, operator_id: str, replies: zenoh.Handler[zenoh.Reply] | FeedbackAnswer) -> FeedbackAnswer:
        if isinstance(replies, FeedbackAnswer):
            return replies
        # One queryable per key: the first reply is the answer (no need to wait for the final message).
        for reply in replies:
            return self._answer_from(reply, operator_id)
        key = keys.operator_feedback(self.run, operator_id)
        reason = f"no reply from operator {operator_id} (not serving {key})"
        return FeedbackAnswer(status=AnswerStatus.TIMEOUT, operator=operator_id, reason=reason)

    def _answer_from(self, reply: zenoh.Reply, operator_id: str) -> FeedbackAnswer:
        sample = reply.ok
        if sample is not None:
            try:
                answer = FeedbackAnswer.from_json(sample.payload.to_bytes())
            except TransportError as err:
                return FeedbackAnswer(status=AnswerStatus.ERROR, operator=operator_id, reason=str(err))
            if answer.operator != operator_id:
                return FeedbackAnswer(
                    status=AnswerStatus.ERROR,
                    operator=operator_id,
                    reason=f"reply names operator {answer.operator!r}, asked {operator_id!r}",
                )
            return answer
        error = reply.err
        text = _text(error.payload) if error is not None else ""
        if text == ZENOH_TIMEOUT:
            return FeedbackAnswer(
                status=AnswerStatus.TIMEOUT,
                operator=operator_id,
                reason=f"operator {operator_id} did not answer within {self.timeout_s} s",
            )
        reason = text or "error reply without a reason"
        return FeedbackAnswer(status=AnswerStatus.ERROR, operator=operator_id, reason=reason)

    def close(self) -> None:
        """Stop tracking liveliness (idempotent; the session stays open)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._subscriber.undeclare()
        except zenoh.ZError as err:
            log.debug("undeclaring the liveliness subscriber failed: %s", err)

    def __enter__(self) -> ZenohBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _text(payload: zenoh.ZBytes) -> str:
    return payload.to_bytes().decode("utf-8", errors="replace")


__all__ = ["ZENOH_TIMEOUT", "OperatorBackend", "ZenohBackend"]
