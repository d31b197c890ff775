"""What a run does when operators go away or stop answering: carry on where the policy allows, else stop.

:class:`OutageGuard` is the authority the env asks during a run; it forwards every query to the pool's
:class:`~operators.authority.PoolAuthority` and watches the operators' liveliness (through the pool's
backend):

* an operator that goes away is logged once (and once more when it comes back);
* under ``round_robin`` and ``least_busy`` the pool assigns the remaining operators, so the run carries
  on, and the steps taken while an operator was gone are counted (``outage_steps`` in ``metrics.csv``);
* when a query has nobody to go to (every operator is gone, or under ``fixed`` assignment the robot's own
  operator, since its answers are part of what the run measures), the guard waits up to ``grace_s``
  for the operator to come back, and otherwise stops the run with :class:`~multicas.errors.OperatorOutage`;
  an operator back within the grace period answers exactly as if it had never left;
* ``max_silent`` feedback requests in a row that get no answer (timeouts, errors: an operator that is
  alive but hung) also stop the run, since every one of them silently counts as no approval.

A run therefore never ends with exit 0 after its episodes silently failed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

from multicas.errors import ConfigError, OperatorOutage
from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.transport.config import wait_until
from operators.authority import PoolAuthority
from operators.pool import OperatorPool

log = logging.getLogger(__name__)

#: How long a query with nobody to answer it waits for its operator to come back.
OUTAGE_GRACE_S = 10.0
#: Feedback requests in a row without an answer that stop a run.
MAX_SILENT = 25


class OutageGuard:
    """The run's authority: the pool, with operator outages made visible (see the module docstring).

    Args:
        pool: the operator pool.
        grace_s: how long a query with nobody to answer it waits for an operator to come back.
        max_silent: unanswered requests in a row that stop the run.
        clock: a monotonic clock (tests).
    """

    def __init__(
        self,
        pool: OperatorPool,
        *,
        grace_s: float = OUTAGE_GRACE_S,
        max_silent: int = MAX_SILENT,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.pool = pool
        self.grace_s = grace_s
        self.max_silent = max_silent
        self.silent = 0
        self._authority: PoolAuthority | None = None
        self._gone: set[str] = set()
        self._clock = clock

    def attach(self, authority: PoolAuthority) -> None:
        """Forward to ``authority`` from now on (the run builds it after the guard)."""
        self._authority = authority

    @property
    def authority(self) -> PoolAuthority:
        """The pool authority the guard forwards to."""
        if self._authority is None:
            raise ConfigError("OutageGuard: no authority attached")
        return self._authority

    def alive(self) -> set[str]:
        """The pool's operators that are alive now (changes are logged)."""
        alive = set(self.authority.assignable())
        gone = set(self.pool.ids) - alive
        if gone - self._gone:
            left = [op for op in self.pool.ids if op in alive]
            if not left:  # the run stops after the grace period, with its own one-line error
                level, then = logging.INFO, f"nobody is left: waiting up to {self.grace_s:g} s"
            elif self.pool.assignment == "fixed":
                level, then = logging.WARNING, f"their robots wait up to {self.grace_s:g} s, then the run stops"
            else:
                level, then = logging.WARNING, f"{', '.join(left)} take their requests"
            log.log(level, "operator(s) %s went away; %s", ", ".join(sorted(gone - self._gone)), then)
        if self._gone - gone:
            log.warning("operator(s) %s are back", ", ".join(sorted(self._gone - gone)))
        self._gone = gone
        return alive

    def outage(self) -> bool:
        """Whether an operator of the pool is gone right now."""
        return bool(set(self.pool.ids) - self.alive())

    def _answerable(self, query: FeedbackQuery, alive: set[str]) -> bool:
        """Whether ``query`` has somebody to go to among ``alive``."""
        needed = self._needed(query)
        return needed <= alive if needed else bool(alive)

    def _needed(self, query: FeedbackQuery) -> set[str]:
        """Who must be alive for ``query`` to have somebody to go to (empty set: anybody will do)."""
        if self.pool.assignment == "fixed":
            return {self.pool.fixed_operator(query.robot_index).id}
        return set()

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        """Forward ``query`` once somebody can answer it (see the module docstring).

        Raises:
            OperatorOutage: nobody came back within ``grace_s``, or ``max_silent`` requests in a row
                were not answered.
        """
        needed = self._needed(query)
        if not self._answerable(query, self.alive()):
            started = self._clock()
            if not wait_until(lambda: self._answerable(query, self.alive()), self.grace_s):
                who = f"operator {', '.join(sorted(needed))} (fixed assignment)" if needed else "every operator"
                raise OperatorOutage(
                    f"{who} of pool {self.pool.source} went away at episode {query.episode} step {query.step} "
                    f"and did not come back within {self.grace_s:g} s"
                )
            log.warning("operators back after %.1f s", self._clock() - started)
        return self._heard(query, self.authority.request(query))

    def request_many(self, queries: Sequence[FeedbackQuery]) -> list[FeedbackAnswer]:
        """:meth:`request` of each query, in order; when each has somebody to go to now (the usual case), the
        pool asks them all at once (if their answers stop the run, the later ones of them were asked too)."""
        alive = self.alive()
        if not all(self._answerable(query, alive) for query in queries):
            return [self.request(query) for query in queries]
        answers = self.authority.request_many(queries)
        for query, answer in zip(queries, answers, strict=True):
            self._heard(query, answer)
        return answers

    def _heard(self, query: FeedbackQuery, answer: FeedbackAnswer) -> FeedbackAnswer:
        """Count ``answer`` towards ``max_silent`` (OperatorOutage when it is reached); returns it."""
        if answer.status.refuses:
            self.silent += 1
            if self.silent >= self.max_silent:
                raise OperatorOutage(
                    f"{self.silent} feedback requests in a row got no answer (last, episode {query.episode} step "
                    f"{query.step}: {answer.reason or answer.status.value})"
                )
        elif answer.status.value == "ok":
            self.silent = 0
        return answer

    def reset(self) -> None:
        """A new episode (forwarded to the pool)."""
        self.authority.reset()
