"""Events from Zenoh's callback threads for one consuming thread, which is woken once per round.

The world hears from its agent processes on Zenoh's threads: replies (decoded there, as they arrive) and
liveliness changes. Handing each event to the world's thread on its own (a ``queue.Queue``) woke that
thread once per reply, a thread switch and a GIL hand-over per agent process per step on a machine whose
cores the agent processes already fill. Collecting the replies on the callback thread and waking the world
once the round is complete: in interleaved launches of 16 agent processes on 2 cores, env steps per second
from the first reset +7-10% (median of the pairs; +15-20% for a first version, on a VM that drifts by 10%).

:meth:`Inbox.expect` names the round and the processes whose replies it waits for; :meth:`Inbox.put`
wakes the consumer only for an event that is not one of those replies, or for the reply that completes
the round. Every event is delivered, in the order it came, and every wait has a deadline.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import Generic, TypeVar

E = TypeVar("E")


class Inbox(Generic[E]):
    """A FIFO of events, woken per round (see the module docstring). Thread-safe."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._events: deque[E] = deque()
        self._round: int | None = None
        self._waiting: set[str] = set()

    def expect(self, round_: int, procs: Iterable[str]) -> None:
        """From now on, a reply of ``round_`` from one of ``procs`` wakes the consumer only if it is the last."""
        with self._cv:
            self._round, self._waiting = round_, set(procs)

    def forget(self, proc: str) -> None:
        """Wait no more for ``proc`` (it left): the others' last reply wakes the consumer."""
        with self._cv:
            self._waiting.discard(proc)

    def done(self) -> None:
        """The round is over: every event wakes the consumer again."""
        with self._cv:
            self._round, self._waiting = None, set()

    def put(self, event: E, reply_of: tuple[int, str] | None = None) -> None:
        """Add ``event``; ``reply_of`` = (round, process) when it is a process's reply for a round."""
        with self._cv:
            self._events.append(event)
            if reply_of is not None and reply_of[0] == self._round and reply_of[1] in self._waiting:
                self._waiting.discard(reply_of[1])
                if self._waiting:
                    return  # the consumer waits for the others: this one is read with them
            self._cv.notify()

    def get(self, deadline: float) -> E | None:
        """The oldest event, waiting until ``deadline`` (``time.monotonic``) at most; None when it passed."""
        with self._cv:
            while not self._events:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cv.wait(remaining)
            return self._events.popleft()
