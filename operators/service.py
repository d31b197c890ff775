"""The operator service: simulated operators answering feedback queries over Zenoh.

Per operator: a queryable on ``multicas/{run}/operators/{op}/feedback`` (one key each: a shared key
returns one reply only) and a liveliness token ``multicas/{run}/operators/{op}/alive`` (declared
after the queryable, so a client that sees the token can query). A query carries a
:class:`~multicas.messages.FeedbackQuery` as JSON; the reply is a
:class:`~multicas.messages.FeedbackAnswer` (status ok, the signal, the operator id) or
``reply_err`` with a one-line reason. Queries are checked against the campus (an action of the
campus's domain; an obstacle action with its kind's complete features and known values) before they
are answered. Bad payloads never stop the service; a status queryable
(``multicas/{run}/status/operators/{zid}``) reports the counters. Every query is finalised
(``with query:``) as soon as it is answered, so the client's ``get`` returns at once instead of
waiting for its timeout.

The answers are those of :func:`operators.authority.answer_query`, i.e. identical to the in-process
backend for the same seed. Who is busy is decided by the client's :class:`PoolAuthority`, on the env
clock; the service itself is stateless apart from its counters.

Command line (``multicas operators``)::

    multicas operators --pool default --campus reference --run demo --seed 0 --listen tcp/127.0.0.1:7448 \\
        --credentials demo.credentials
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import sys
import threading
from collections.abc import Iterable, Sequence

import zenoh

from multicas.campus import Campus, load_campus
from multicas.errors import ConfigError, TransportError
from multicas.messages import FeedbackQuery
from multicas.transport import keys
from multicas.transport.config import add_zenoh_arguments, auth_from_args, config_from_args, open_session
from multicas.transport.process import MAX_SEED, bounded_int, run_service, service_parser, wait_stopped
from multicas.transport.status import HealthEndpoint
from multicas.validation import RecordRules
from operators.authority import answer_query, pool_ids
from operators.pool import OperatorPool, SimulatedOperator, load_pool

log = logging.getLogger(__name__)


class OperatorService:
    """Serve the operators of ``pool`` on a Zenoh session (see the module docstring).

    Args:
        session: an open Zenoh session (not closed by this object).
        pool: the operator pool.
        run: the run id (part of every key).
        seed: root seed of the answers' randomness.
        operators: serve only these operator ids (default: the whole pool), e.g. one per process.

    Raises:
        ConfigError: invalid run id, seed or operator id. TransportError: a declaration failed.
    """

    def __init__(
        self,
        session: zenoh.Session,
        pool: OperatorPool,
        *,
        run: str,
        seed: int,
        operators: Iterable[str] | None = None,
        campus: Campus | None = None,
    ) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise ConfigError(f"OperatorService: seed must be an integer >= 0, got {seed!r}")
        self.run = keys.validate_id(run, "run")
        self.pool = pool
        self.seed = seed
        self.rules = None if campus is None else RecordRules.for_campus(campus)
        self.good = 0
        self.bad = 0
        self.failures = 0
        self._by_operator: dict[str, list[int]] = {}
        self._lock = threading.Lock()
        self._session = session
        self._served: dict[str, tuple[zenoh.Queryable[None], zenoh.LivelinessToken]] = {}
        self._health: HealthEndpoint | None = None
        try:
            for op_id in pool_ids(pool, operators):
                self._declare(pool.get(op_id))
            self._health = HealthEndpoint(session, run, "operators", str(session.zid()), self._status)
        except (TransportError, ConfigError):
            self.close()
            raise

    def _declare(self, operator: SimulatedOperator) -> None:
        key = keys.operator_feedback(self.run, operator.id)
        self._by_operator.setdefault(operator.id, [0, 0])
        try:
            queryable = self._session.declare_queryable(key, functools.partial(self._on_query, operator), complete=True)
            token = self._session.liveliness().declare_token(keys.operator_alive(self.run, operator.id))
        except zenoh.ZError as err:
            raise TransportError(f"operator {operator.id}: declaring {key} failed: {err}") from err
        self._served[operator.id] = (queryable, token)

    def _on_query(self, operator: SimulatedOperator, query: zenoh.Query) -> None:
        with query:
            try:
                payload = query.payload
                if payload is None:
                    raise TransportError("feedback_query: empty payload")
                request = FeedbackQuery.from_json(payload.to_bytes())
                if request.run != self.run:
                    raise TransportError(f"feedback_query: run {request.run!r} is not {self.run!r}")
                problem = None if self.rules is None else self.rules.query_problem(request.action, request.features)
                if problem is not None:
                    raise TransportError(f"feedback_query: {problem}")
                answer = answer_query(operator, request, self.seed)
            except TransportError as err:
                self._count(operator.id, good=False)
                log.debug("operator %s rejected a query: %s", operator.id, err)
                self._reply(query, operator, str(err).encode("utf-8"), error=True)
                return
            except Exception as err:  # the service boundary: never let one query kill the callback
                self._count(operator.id, good=False)
                with self._lock:
                    self.failures += 1
                log.exception("operator %s failed on a query", operator.id)
                self._reply(query, operator, f"internal error: {type(err).__name__}".encode(), error=True)
                return
            self._count(operator.id, good=True)
            self._reply(query, operator, answer.to_json(), error=False)

    def _reply(self, query: zenoh.Query, operator: SimulatedOperator, payload: bytes, *, error: bool) -> None:
        try:
            if error:
                query.reply_err(payload)
            else:
                query.reply(
                    keys.operator_feedback(self.run, operator.id), payload, encoding=zenoh.Encoding.APPLICATION_JSON
                )
        except zenoh.ZError as err:  # e.g. the client timed out, or the session is closing
            log.warning("operator %s could not reply: %s", operator.id, err)

    def _count(self, operator_id: str, *, good: bool) -> None:
        with self._lock:
            if good:
                self.good += 1
            else:
                self.bad += 1
            self._by_operator[operator_id][0 if good else 1] += 1

    @property
    def serving(self) -> list[str]:
        """The operators currently served, in pool order."""
        return [op for op in self.pool.ids if op in self._served]

    def _status(self) -> tuple[bool, str | None, dict[str, int], dict[str, dict[str, object]]]:
        with self._lock:
            counters = {"good": self.good, "bad": self.bad, "failures": self.failures, "serving": len(self._served)}
        return True, None, counters, {}

    def stats(self) -> dict[str, dict[str, int]]:
        """Per operator: good and bad requests so far."""
        with self._lock:
            return {op: {"good": g, "bad": b} for op, (g, b) in self._by_operator.items()}

    def remove(self, operator_id: str) -> None:
        """Stop serving one operator (simulates it leaving): its token goes first, then its queryable.

        Raises:
            ConfigError: the operator is not served.
        """
        entry = self._served.pop(operator_id, None)
        if entry is None:
            raise ConfigError(f"operator {operator_id!r} is not served (serving: {', '.join(self.serving)})")
        queryable, token = entry
        for entity in (token, queryable):
            try:
                entity.undeclare()
            except zenoh.ZError as err:
                log.debug("undeclare for operator %s failed: %s", operator_id, err)
        log.info("operator %s left run %s", operator_id, self.run)

    def close(self) -> None:
        """Stop serving every operator (idempotent; the session stays open)."""
        for operator_id in list(self._served):
            self.remove(operator_id)
        if self._health is not None:
            self._health.close()
            self._health = None

    def __enter__(self) -> OperatorService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(argv: Sequence[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """``multicas operators``: serve a pool's simulated operators over Zenoh until SIGINT/SIGTERM.

    Returns:
        0 on a clean stop, 2 for bad input (one-line error on stderr), 1 if Zenoh cannot open.
    """
    parser = service_parser(
        "multicas operators",
        "Serve a pool's simulated operators over Zenoh until stopped (SIGINT or SIGTERM): one feedback "
        "queryable and one liveliness token per operator. Answers are keyed on the seed, the operator, the "
        "robot, the episode and the step, so they do not depend on message order.",
    )
    parser.add_argument("--pool", required=True, help="pool file, or a built-in pool (paper, default)")
    parser.add_argument("--campus", default="reference", help="campus the pool's rules refer to")
    parser.add_argument("--run", required=True, help="run id")
    parser.add_argument("--seed", type=bounded_int(0, MAX_SEED), default=0, help="root seed of the operators' answers")
    parser.add_argument(
        "--operator",
        action="append",
        default=None,
        dest="operators",
        metavar="ID",
        help="serve only this operator (repeatable; default: the whole pool)",
    )
    add_zenoh_arguments(parser)

    def serve(args: argparse.Namespace, event: threading.Event) -> None:
        keys.validate_id(args.run, "run")
        config = config_from_args(args)
        campus = load_campus(args.campus)
        pool = load_pool(args.pool, campus)
        auth = auth_from_args(args, run=args.run, role="operators", what="multicas operators")
        config = dataclasses.replace(config, auth=auth)
        with (
            open_session(config) as session,
            OperatorService(
                session, pool, run=args.run, seed=args.seed, operators=args.operators, campus=campus
            ) as service,
        ):
            log.info("ready: operators %s serving run %s", ",".join(service.serving), args.run)
            wait_stopped(event)
            log.info("stopping: %s", service.stats())

    return run_service(parser, argv, stop, serve)


if __name__ == "__main__":
    sys.exit(main())
