"""The exception hierarchy: one base class, a few specific subclasses."""

from __future__ import annotations


class MulticasError(Exception):
    """Base class of every error multicas raises on purpose."""


class ConfigError(MulticasError, ValueError):
    """A configuration, command-line flag or input file is invalid (message: ``where: reason``)."""


class ModelError(MulticasError, ValueError):
    """An SSP or CAS model is malformed (rows not summing to 1, goal unreachable, ...)."""


class PlanningError(MulticasError, RuntimeError):
    """The planner did not converge; the message carries the residual."""


class NotFittedError(MulticasError, AttributeError):
    """A feedback profile was used before it was fitted."""


class TransportError(MulticasError):
    """A message could not be sent, received or decoded."""


class FeedbackTimeout(TransportError, TimeoutError):
    """No operator answered a feedback query in time."""


class ServiceFailure(TransportError):
    """A service (or one of its workers) failed and could not recover; the message says why."""


class OperatorOutage(TransportError):
    """The operators a run needs went away and did not come back in time."""


class RunInterrupted(MulticasError):
    """A run was stopped by a signal (SIGINT, SIGTERM) after finishing some episodes.

    Attributes:
        signum: the signal number (the command exits with ``128 + signum``).
    """

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum
