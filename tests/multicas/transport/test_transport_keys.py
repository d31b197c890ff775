"""Tests of multicas.transport.keys: the key expressions, parsed back, and the ids they accept."""

from __future__ import annotations

import pytest
import zenoh

from multicas.errors import ConfigError
from multicas.transport import (
    keys,
)


def test_keys_follow_the_architecture() -> None:
    assert keys.operator_feedback("r1", "op_a") == "multicas/r1/operators/op_a/feedback"
    assert keys.operator_alive("r1", "op_a") == "multicas/r1/operators/op_a/alive"
    assert keys.operators_alive_all("r1") == "multicas/r1/operators/*/alive"
    assert keys.operators_feedback_all("r1") == "multicas/r1/operators/*/feedback"
    assert keys.feedback_records("r1", "robot_0") == "multicas/r1/feedback/robot_0"
    assert keys.feedback_records_all("r1") == "multicas/r1/feedback/*"
    assert keys.discovery_features("r1") == "multicas/r1/discovery/features"
    assert keys.discovery_step("r1") == "multicas/r1/discovery/step"
    for key in (keys.operator_feedback("r-1.x", "op_a"), keys.operators_alive_all("r"), keys.feedback_records_all("r")):
        assert str(zenoh.KeyExpr(key)) == key  # canonical key expressions
    assert zenoh.KeyExpr(keys.operators_alive_all("r")).includes(keys.operator_alive("r", "op_b"))
    assert not zenoh.KeyExpr(keys.operators_alive_all("r")).includes(keys.operator_alive("r2", "op_b"))


def test_keys_parse_back() -> None:
    assert keys.operator_from_alive("r", keys.operator_alive("r", "op_x")) == "op_x"
    assert keys.operator_from_alive("r", keys.operator_alive("other", "op_x")) is None
    assert keys.operator_from_alive("r", "multicas/r/operators/a/b/alive") is None
    assert keys.robot_from_records("r", keys.feedback_records("r", "robot_3")) == "robot_3"
    assert keys.robot_from_records("r", "multicas/r/feedback/a/b") is None
    assert keys.robot_from_records("r", "multicas/q/feedback/a") is None


@pytest.mark.parametrize(
    "bad", ["", "a/b", "a*", "**", "a?b", "a#b", "a$b", "a b", "tab\t", "@admin", "é\n", 7, None, "x" * 200]
)
def test_invalid_ids_are_rejected(bad: object) -> None:
    with pytest.raises(ConfigError, match="id"):
        keys.operator_feedback("run", bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="run id"):
        keys.discovery_step(bad)  # type: ignore[arg-type]
