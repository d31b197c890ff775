"""Stopping a run gracefully on SIGINT / SIGTERM: finish nothing new, keep everything finished.

:func:`stop_on_signals` installs handlers (main thread only) that set a :class:`StopRequest`; the run
loop checks it between env steps and raises :class:`~multicas.errors.RunInterrupted`, after which the
run writes its summary for the episodes it finished. A second signal raises at once.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

from multicas.errors import RunInterrupted


class StopRequest:
    """A request to stop a run, with the signal that asked for it."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def set(self, signum: int = signal.SIGINT) -> None:
        """Ask the run to stop (as if ``signum`` had arrived)."""
        self.signum = int(signum)

    def check(self) -> None:
        """Raise RunInterrupted if a stop was asked for."""
        if self.signum is not None:
            raise RunInterrupted(f"interrupted by {signal.Signals(self.signum).name}", self.signum)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """A StopRequest that SIGINT and SIGTERM set (handlers restored on exit; main thread only)."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if request.signum is not None:  # the second signal: stop now
            raise RunInterrupted(f"interrupted by {signal.Signals(signum).name} (twice)", signum)
        request.set(signum)

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield request
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
