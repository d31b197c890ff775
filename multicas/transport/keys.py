"""Key expressions: the only place in multicas where Zenoh keys are built.

Every key starts with ``multicas/{run}`` so several runs can share one Zenoh network without
seeing each other::

    multicas/{run}/operators/{operator}/feedback   queryable, one key per operator
    multicas/{run}/operators/{operator}/alive      liveliness token of that operator
    multicas/{run}/feedback/{robot}                FeedbackRecord stream of one robot
    multicas/{run}/discovery/features              FeatureUpdate stream (with history)
    multicas/{run}/discovery/step                  queryable: run feature discovery now
    multicas/{run}/discovery/alive                 liveliness token of the discovery service
    multicas/{run}/acks/{robot}                    the store's acknowledgements of a robot's records
    multicas/{run}/status/{service}/{instance}     queryable: a service's health and counters

Ids (run, robot, operator) are single key chunks: non-empty, at most :data:`MAX_ID_LENGTH`
characters, no ``/``, no wildcard or reserved character (``*``, ``?``, ``#``, ``$``), no whitespace,
and not starting with ``@`` (Zenoh's admin space). An invalid id raises
:class:`~multicas.errors.ConfigError` before anything reaches the network.
"""

from __future__ import annotations

from multicas.validation import MAX_ID_LENGTH, validate_id

__all__ = ["MAX_ID_LENGTH", "PREFIX", "validate_id"]

PREFIX = "multicas"


def _run(run: str) -> str:
    return f"{PREFIX}/{validate_id(run, 'run')}"


def operator_feedback(run: str, operator: str) -> str:
    """The queryable key of one operator: ``multicas/{run}/operators/{operator}/feedback``."""
    return f"{_run(run)}/operators/{validate_id(operator, 'operator')}/feedback"


def operators_feedback_all(run: str) -> str:
    """Every operator's queryable of a run: ``multicas/{run}/operators/*/feedback`` (one reply each)."""
    return f"{_run(run)}/operators/*/feedback"


def operator_alive(run: str, operator: str) -> str:
    """The liveliness token of one operator: ``multicas/{run}/operators/{operator}/alive``."""
    return f"{_run(run)}/operators/{validate_id(operator, 'operator')}/alive"


def operators_alive_all(run: str) -> str:
    """The liveliness tokens of every operator of a run: ``multicas/{run}/operators/*/alive``."""
    return f"{_run(run)}/operators/*/alive"


def operator_from_alive(run: str, key: str) -> str | None:
    """The operator id in a key made by :func:`operator_alive`, or None if ``key`` is not one."""
    head, tail = f"{_run(run)}/operators/", "/alive"
    key = str(key)
    if not (key.startswith(head) and key.endswith(tail)):
        return None
    op = key[len(head) : len(key) - len(tail)]
    return op if op and "/" not in op else None


def feedback_records(run: str, robot: str) -> str:
    """The record stream of one robot: ``multicas/{run}/feedback/{robot}``."""
    return f"{_run(run)}/feedback/{validate_id(robot, 'robot')}"


def feedback_records_all(run: str) -> str:
    """The record streams of every robot of a run: ``multicas/{run}/feedback/*``."""
    return f"{_run(run)}/feedback/*"


def robot_from_records(run: str, key: str) -> str | None:
    """The robot id in a key made by :func:`feedback_records`, or None if ``key`` is not one."""
    head = f"{_run(run)}/feedback/"
    key = str(key)
    if not key.startswith(head):
        return None
    robot = key[len(head) :]
    return robot if robot and "/" not in robot else None


def discovery_features(run: str) -> str:
    """The FeatureUpdate stream: ``multicas/{run}/discovery/features``."""
    return f"{_run(run)}/discovery/features"


def discovery_step(run: str) -> str:
    """The discovery service's queryable: ``multicas/{run}/discovery/step``."""
    return f"{_run(run)}/discovery/step"


def discovery_alive(run: str) -> str:
    """The discovery service's liveliness token: ``multicas/{run}/discovery/alive``."""
    return f"{_run(run)}/discovery/alive"


def record_acks(run: str, robot: str) -> str:
    """The acknowledgements of one robot's records: ``multicas/{run}/acks/{robot}``."""
    return f"{_run(run)}/acks/{validate_id(robot, 'robot')}"


def status(run: str, service: str, instance: str) -> str:
    """A service's status queryable: ``multicas/{run}/status/{service}/{instance}``."""
    return f"{_run(run)}/status/{validate_id(service, 'service')}/{validate_id(instance, 'instance')}"


def status_all(run: str) -> str:
    """Every status queryable of a run: ``multicas/{run}/status/**``."""
    return f"{_run(run)}/status/**"
