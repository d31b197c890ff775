"""Supervised worker threads: a failure is logged, counted and the worker restarted, or the service gives up.

A service runs its long-lived loops (the discovery service's writer and step worker) under one
:class:`Supervisor`. When a loop raises, the supervisor logs the error with its traceback, counts a
restart and runs the loop again after a short back-off (0.05 s, doubling up to 2 s). A loop that fails
more than ``max_restarts`` times within ``window_s`` seconds cannot recover (a broken disk, a closed
store): the supervisor then marks the service *fatal* and calls ``on_fatal(reason)`` once, so that a
service process can exit non-zero and a supervisor above it (systemd, a test, a shell) sees it.
A loop that returns normally has finished (the service is closing).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

log = logging.getLogger(__name__)


class Supervisor:
    """Run and restart the worker loops of one service (see the module docstring).

    Args:
        service: the service's name, for messages.
        max_restarts: restarts allowed within ``window_s`` before the service is declared fatal.
        window_s: the window of ``max_restarts``.
        on_fatal: called once (from the failing worker's thread) with the reason when a worker gives up.
    """

    def __init__(
        self,
        service: str,
        *,
        max_restarts: int = 5,
        window_s: float = 60.0,
        on_fatal: Callable[[str], None] | None = None,
    ) -> None:
        self.service = service
        self.max_restarts = int(max_restarts)
        self.window_s = float(window_s)
        self.fatal: str | None = None
        self._on_fatal = on_fatal
        self._lock = threading.Lock()
        self._threads: dict[str, threading.Thread] = {}
        self._restarts: dict[str, int] = {}
        self._stopping = threading.Event()

    def start(self, name: str, loop: Callable[[], None]) -> threading.Thread:
        """Start ``loop`` in a daemon thread called ``{service}-{name}``, restarted when it raises."""
        thread = threading.Thread(target=self._run, args=(name, loop), name=f"{self.service}-{name}", daemon=True)
        with self._lock:
            self._threads[name] = thread
            self._restarts.setdefault(name, 0)
        thread.start()
        return thread

    def _run(self, name: str, loop: Callable[[], None]) -> None:
        failures: deque[float] = deque()
        delay = 0.05
        while True:
            try:
                loop()
                return
            except Exception as err:  # the supervision boundary: every failure is logged and counted
                now = time.monotonic()
                failures.append(now)
                while failures and now - failures[0] > self.window_s:
                    failures.popleft()
                with self._lock:
                    self._restarts[name] += 1
                    restarts = self._restarts[name]
                if self._stopping.is_set():
                    log.debug("%s %s ended while stopping: %s", self.service, name, err)
                    return
                if len(failures) > self.max_restarts:
                    reason = (
                        f"{self.service} {name} failed {len(failures)} times within {self.window_s:g} s, "
                        f"last: {type(err).__name__}: {err}"
                    )
                    log.error("%s; giving up", reason, exc_info=err)
                    self._give_up(reason)
                    return
                log.error("%s %s failed (restart %d): %s: %s", self.service, name, restarts, type(err).__name__, err)
                log.debug("traceback of the %s %s failure", self.service, name, exc_info=err)
                if self._stopping.wait(delay):
                    return
                delay = min(delay * 2, 2.0)

    def _give_up(self, reason: str) -> None:
        with self._lock:
            if self.fatal is not None:
                return
            self.fatal = reason
        if self._on_fatal is not None:
            self._on_fatal(reason)

    def declare_fatal(self, reason: str) -> None:
        """Give up from outside a worker (e.g. a check that found the store unusable)."""
        log.error("%s: %s; giving up", self.service, reason)
        self._give_up(reason)

    def stopping(self) -> None:
        """The service is closing: failures from now on end their worker instead of restarting it."""
        self._stopping.set()

    def join(self, timeout_s: float, names: tuple[str, ...] | None = None) -> None:
        """Wait (at most ``timeout_s`` in all) for every worker (or the ``names`` ones) to end."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            threads = [t for n, t in self._threads.items() if names is None or n in names]
        for thread in threads:
            if thread is not threading.current_thread():
                thread.join(max(deadline - time.monotonic(), 0.0))

    def restarts(self) -> int:
        """Restarts of every worker so far."""
        with self._lock:
            return sum(self._restarts.values())

    def workers(self) -> dict[str, dict[str, object]]:
        """Per worker: whether its thread is alive and how often it was restarted."""
        with self._lock:
            return {
                name: {"alive": thread.is_alive(), "restarts": self._restarts[name]}
                for name, thread in self._threads.items()
            }

    @property
    def healthy(self) -> bool:
        """No worker gave up."""
        return self.fatal is None
