"""The default authority of the campus env: an instant human who approves everything.

The env never imports :mod:`operators`; a real pool of operators (in process or over Zenoh) is
injected through the :class:`multicas.messages.Authority` protocol. :class:`ApproveAll` is what the
env uses when none is given, and what benchmarks use as the "instant authority".
"""

from __future__ import annotations

from multicas.messages import FeedbackAnswer, FeedbackQuery
from multicas.types import AnswerStatus, Signal

_OPERATOR = "auto"
_ANSWERS: dict[int, FeedbackAnswer] = {
    0: FeedbackAnswer(status=AnswerStatus.OK, signal=None, operator=_OPERATOR),
    1: FeedbackAnswer(status=AnswerStatus.OK, signal=Signal.APPROVE.value, operator=_OPERATOR),
    2: FeedbackAnswer(status=AnswerStatus.OK, signal=Signal.NONE.value, operator=_OPERATOR),
}


class ApproveAll:
    """Answers at once: level 0 "I did it" (no signal), level 1 approve, level 2 none; operator "auto".

    Attributes:
        calls: number of queries answered since construction (reset() does not clear it).
    """

    operator = _OPERATOR

    def __init__(self) -> None:
        self.calls = 0

    def request(self, query: FeedbackQuery) -> FeedbackAnswer:
        """Approve ``query`` (status ``ok``)."""
        self.calls += 1
        return _ANSWERS[query.level]

    def reset(self) -> None:
        """Nothing to forget: this authority is never busy."""

    def __repr__(self) -> str:
        return "ApproveAll()"


__all__ = ["ApproveAll"]
