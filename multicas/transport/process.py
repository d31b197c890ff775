"""Helpers for the long-running entry points (router, operators, discovery): logging and stopping.

Each service ``main`` configures logging (never the library), installs SIGINT/SIGTERM handlers that
set a :class:`threading.Event`, logs one ``ready`` line once it serves, and returns when the event is
set. Tests may pass their own event and call ``main`` from a thread (no signals are installed then).
:class:`ServiceProcess` starts such a service as a child process and waits for its ready line.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from types import FrameType
from typing import NoReturn

import zenoh

from multicas.errors import ConfigError, TransportError

LOG_LEVELS: tuple[str, ...] = ("DEBUG", "INFO", "WARNING", "ERROR")


def configure_logging(level: str = "INFO", *, zenoh_errors: bool = True) -> None:
    """Configure stderr logging for an entry point (no-op if the application configured it already);
    ``zenoh_errors``: Zenoh logs its own errors on stderr too (the services; ``multicas`` itself reports
    what failed in its one-line error instead).

    Matplotlib's own warnings (a font it falls back from with a stale font cache, say) say nothing about
    the run and would come before a command's one-line error, so only its errors are shown.
    """
    logging.basicConfig(level=getattr(logging, level), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    for name in ("multicas", "operators"):
        logging.getLogger(name).setLevel(getattr(logging, level))
    logging.getLogger("matplotlib").setLevel(max(logging.ERROR, getattr(logging, level)))
    if zenoh_errors:
        zenoh.init_log_from_env_or("error")


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


#: The seeds every entry point accepts (numpy's SeedSequence takes any integer >= 0; 2**63 - 1 keeps
#: every seed a 64-bit SQLite and JSON integer).
MAX_SEED = 2**63 - 1


def bounded_int(low: int, high: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``low .. high`` (argparse turns the ValueError into one line)."""

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid integer {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} is outside {low}..{high}")
        return value

    parse.__name__ = "integer"
    return parse


def service_parser(prog: str, description: str) -> OneLineParser:
    """The parser of a service entry point, with ``--log-level``."""
    parser = OneLineParser(prog=prog, description=description)
    parser.add_argument(
        "--log-level",
        type=str.upper,
        choices=LOG_LEVELS,
        default="INFO",
        help="what the service logs on stderr (default %(default)s)",
    )
    return parser


def run_service(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    stop: threading.Event | None,
    serve: Callable[[argparse.Namespace, threading.Event], None],
) -> int:
    """The shared body of every service ``main``: parse, configure logging, serve until stopped.

    ``serve(args, event)`` declares the service, logs its ``ready`` line and returns once ``event`` is set
    (see :func:`wait_stopped`). Returns 0 on a clean stop, 2 for bad input (one line on stderr) and 1 when
    Zenoh cannot open.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 2
    configure_logging(args.log_level)
    try:
        with stop_on_signals(stop) as event:
            serve(args, event)
    except ConfigError as err:
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    except TransportError as err:
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 1
    return 0


def wait_stopped(event: threading.Event, poll_s: float = 0.1) -> None:
    """Block until ``event`` is set (polling, so that signal handlers get to run)."""
    while not event.wait(poll_s):
        pass


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event | None = None) -> Iterator[threading.Event]:
    """Yield an event that SIGINT/SIGTERM set (handlers restored on exit).

    Signal handlers can only be installed from the main thread; elsewhere the event is returned as is
    and the caller is expected to set it.
    """
    event = stop if stop is not None else threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        event.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield event
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class ServiceProcess:
    """A service started as a child process, ready once it logged its ``ready`` line.

    Example:
        >>> with ServiceProcess(["-m", "multicas.transport.router", "--listen", ep]) as router:  # doctest: +SKIP
        ...     ...

    Args:
        args: arguments after the Python executable (e.g. ``["-m", "operators.service", ...]``).
        ready_timeout_s: how long to wait for the ready line.
        env: environment of the child (default: inherited).
        prefix: a command the interpreter runs under (``["ip", "netns", "exec", "NAME"]`` starts the
            service in a network namespace).

    Raises:
        TransportError: the process exited or stayed silent before it was ready; the message
            carries its last stderr lines.
    """

    def __init__(
        self,
        args: Sequence[str],
        *,
        ready_timeout_s: float = 20.0,
        env: Mapping[str, str] | None = None,
        prefix: Sequence[str] = (),
    ) -> None:
        self.args = list(args)
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._proc = subprocess.Popen(
            [*prefix, sys.executable, *self.args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=None if env is None else dict(env),
        )
        self._reader = threading.Thread(target=self._read, name="service-stderr", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + ready_timeout_s
        while not self._ready.wait(0.05):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self._reader.join(timeout=1.0)
                self.stop()
                tail = " | ".join(self.lines[-5:])
                raise TransportError(f"service {' '.join(self.args)} not ready (exit {self._proc.returncode}): {tail}")

    def _read(self) -> None:
        stream = self._proc.stderr
        if stream is None:
            return
        for line in stream:
            self.lines.append(line.rstrip("\n"))
            if " ready: " in line or line.startswith("ready: "):
                self._ready.set()

    @property
    def returncode(self) -> int | None:
        """The exit code, or None while it runs."""
        return self._proc.poll()

    @property
    def pid(self) -> int:
        """The child's process id."""
        return int(self._proc.pid)

    def kill(self, timeout_s: float = 10.0) -> int:
        """SIGKILL (no chance to clean up, as in a crash) and wait; returns the exit code."""
        if self._proc.poll() is None:
            self._proc.kill()
        return self.wait(timeout_s)

    def wait(self, timeout_s: float) -> int:
        """Wait for the child to exit by itself; returns the exit code.

        Raises:
            TransportError: it is still running after ``timeout_s``.
        """
        try:
            code = self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise TransportError(f"service {' '.join(self.args)} still runs after {timeout_s} s") from None
        self._finish()
        return int(code)

    def _finish(self) -> None:
        """After the child exited: let the reader take its last lines, then close the pipe."""
        self._reader.join(timeout=1.0)
        if self._proc.stderr is not None and not self._reader.is_alive():
            self._proc.stderr.close()

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, wait (SIGKILL after ``timeout_s``); returns the exit code."""
        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGTERM)
            try:
                self._proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=timeout_s)
        self._finish()
        return int(self._proc.returncode)

    def __enter__(self) -> ServiceProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
