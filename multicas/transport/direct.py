"""Zenoh callbacks on Zenoh's own thread, and a publisher that may put from them.

A plain callable as a subscriber's handler runs on a Python thread of its own: every sample is handed from
Zenoh's thread to it, a thread switch per message. :func:`on_zenoh_thread` runs the callback on Zenoh's
thread itself (``indirect=False``): for the agent processes, which answer every world message from their
callback, and the world, which decodes every reply in its callback, 16 agent processes on 2 cores spent
9-13% less CPU per env step and ran 8-14% more env steps per second (pair medians of three sets of
interleaved launches; ``benchmarks/distributed.py --cpu``).

The catch: a launched piece runs all of Zenoh's tasks on one thread (``PIECE_RUNTIME``'s handover), so a
put from such a callback of more than one batch (64 KiB) never returns: it waits for the transmission
task, which waits for the callback's thread (measured: a 100 KB put blocked for good, a 60 KB one went
through). :class:`CallbackPublisher` puts a small payload at once and hands a larger one, and everything
after it while it is pending (the order is kept), to a sender thread of its own.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import TypeVar

import zenoh

log = logging.getLogger(__name__)

T = TypeVar("T")
#: The largest payload put at once from a callback (well under one batch of 64 KiB with its headers).
DIRECT_PUT_BYTES = 16 * 1024


def on_zenoh_thread(callback: Callable[[T], object]) -> zenoh.handlers.Callback[T]:
    """``callback`` as a handler run on Zenoh's thread: it must not block, and put only through
    :class:`CallbackPublisher`."""
    return zenoh.handlers.Callback(callback, indirect=False)


class CallbackPublisher:
    """A publisher that callbacks on Zenoh's thread may put to (see the module docstring). Thread-safe.

    Args:
        publisher: the declared publisher (undeclared by :meth:`undeclare`).
        name: names the sender thread.
    """

    def __init__(self, publisher: zenoh.Publisher, name: str) -> None:
        self.publisher, self.name = publisher, name
        self._cv = threading.Condition()
        self._backlog: deque[bytes] = deque()
        self._sender: threading.Thread | None = None
        self._closed = False

    def put(self, payload: bytes) -> None:
        """Put ``payload``: at once if it is small and nothing waits before it, else from the sender thread."""
        with self._cv:
            if len(payload) <= DIRECT_PUT_BYTES and not self._backlog:
                self.publisher.put(payload)  # under the lock: the sender cannot start a put meanwhile
                return
            self._backlog.append(payload)
            if self._sender is None:
                self._sender = threading.Thread(target=self._send_loop, name=f"{self.name}-sender", daemon=True)
                self._sender.start()
            self._cv.notify()

    def _send_loop(self) -> None:
        while True:
            with self._cv:
                while not self._backlog and not self._closed:
                    self._cv.wait()
                if not self._backlog:
                    return
                payload = self._backlog[0]  # left in the backlog until sent: later puts queue behind it
            try:
                self.publisher.put(payload)
            except zenoh.ZError as err:
                log.warning("%s: a put failed: %s", self.name, err)
            with self._cv:
                self._backlog.popleft()
                self._cv.notify_all()

    def undeclare(self, timeout_s: float = 5.0) -> None:
        """Send what is pending (``timeout_s`` at most), stop the sender and undeclare the publisher."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
            self._cv.wait_for(lambda: not self._backlog, timeout_s)
        if self._sender is not None:
            self._sender.join(timeout_s)
        self.publisher.undeclare()
