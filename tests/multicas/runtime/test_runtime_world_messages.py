"""The world/agent messages: round trips, and total decoders (any bytes decode or give a TransportError)."""

from __future__ import annotations

import contextlib
import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from multicas.errors import TransportError
from multicas.feedback import FeedbackRecord
from multicas.runtime.world_messages import (
    AgentReply,
    WorldMessage,
    decode_reset,
    decode_step,
    reset_observation,
    step_observation,
)
from multicas.types import AnswerStatus, Signal

DOOR = {"region": "b1", "size": "small", "color": "red", "mechanism": "push", "state": "closed", "time_of_day": "day"}


def record(robot: str = "robot_0", step: int = 3) -> FeedbackRecord:
    return FeedbackRecord(
        record_id=FeedbackRecord.new_id("w", robot, 0, step),
        robot=robot,
        operator="op_paper",
        episode=0,
        step=step,
        action="open",
        level=1,
        signal="approve",
        features=DOOR,
        run="w",
    )


def step_info() -> dict[str, object]:
    return {
        "pose": (2, 3, 1, "closed"),
        "globals": {"time_of_day": "day"},
        "status": AnswerStatus.OK,
        "signal": Signal.APPROVE,
        "operator": "op_paper",
        "action": "open",
        "level": 1,
        "features": DOOR,
        "step": 7,
        "waited": False,
        "at_goal": False,
    }


def test_a_world_step_round_trips_with_every_robot_keyed() -> None:
    message = WorldMessage(
        kind="step",
        round=12,
        robots={"robot_0": step_observation(step_info(), -1.5, 17), "robot_1": step_observation(step_info(), 0.0, 27)},
        live=("robot_1",),
        records=(record(),),
        updates={"robot_0": {"active": {"door": ["region", "state"]}, "version": 2}},
    )
    back = WorldMessage.from_json(message.to_json())
    assert back.kind == "step"
    assert back.round == 12
    assert back.live == ("robot_1",)
    assert back.records == (record(),)
    info, reward = decode_step(back.robots["robot_0"], "step of robot_0")
    assert reward == -1.5
    assert info["pose"] == (2, 3, 1, "closed")
    assert info["status"] is AnswerStatus.OK
    assert info["signal"] is Signal.APPROVE
    assert info["executed"] == 17
    assert info["features"] == DOOR
    assert back.updates["robot_0"]["version"] == 2


def test_a_reset_observation_round_trips() -> None:
    obs = reset_observation((0, 1, -1, ""), {"time_of_day": "night"}, ("a", "b"), (4, 5))
    decoded = decode_reset(json.loads(json.dumps(obs)), "reset")
    assert decoded == {"pose": (0, 1, -1, ""), "globals": {"time_of_day": "night"}, "task": ("a", "b"), "goal": (4, 5)}


def test_a_reply_round_trips_with_nan_scores() -> None:
    reply = AgentReply(
        kind="act",
        proc="robot_0",
        round=3,
        actions={"robot_0": 27, "robot_1": 0},
        records=(record(),),
        starts={"robot_0": {"regret": 1.25, "obstacle": 0.5, "all_states": 0.9, "visited": 1.0, "expected_cost": 12.0,
                            "task_regret": float("nan"), "features": "door:region+state;crosswalk:region;global:"}},
        baselines=(("robot_0", "level0", 0.2, 0.7, 0.95),),
    )  # fmt: skip
    back = AgentReply.from_json(reply.to_json())
    assert back.actions == {"robot_0": 27, "robot_1": 0}
    assert back.records == (record(),)
    assert math.isnan(back.starts["robot_0"]["task_regret"])
    assert back.starts["robot_0"]["regret"] == 1.25
    assert back.baselines == (("robot_0", "level0", 0.2, 0.7, 0.95),)


def _reply(**changes: object) -> bytes:
    body = {"schema": 1, "type": "agent_reply", "kind": "act", "proc": "robot_0", "round": 1, "robots": [],
            "actions": {}, "records": [], "starts": {}, "baselines": []}  # fmt: skip
    body.update(changes)
    return json.dumps(body).encode()


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"\xff\xfe", "not UTF-8"),
        (b"[1, 2]", "JSON object"),
        (_reply(kind="dance"), "kind"),
        (_reply(actions={"robot_0": 28}), "0..27"),
        (_reply(actions={"robot_0": True}), "0..27"),
        (_reply(actions={"robot/0": 1}), "forbidden"),
        (_reply(proc=""), "non-empty"),
        (_reply(round=-1), "round"),
        (_reply(records=[{"not": "a text"}]), "JSON texts"),
        (_reply(records=["{}"]), "schema"),
        (_reply(starts={"robot_0": {"regret": "high"}}), "number"),
        (_reply(starts={"robot_0": []}), "object"),
        (_reply(baselines=[["robot_0", "level0", 1.0]]), "baseline"),
        (_reply(robots="robot_0"), "wrong type"),
        (b'{"schema": 1, "type": "agent_reply"}', "missing field"),
    ],
)
def test_a_bad_reply_gives_a_one_line_transport_error(payload: bytes, reason: str) -> None:
    with pytest.raises(TransportError, match=reason) as err:
        AgentReply.from_json(payload)
    assert "\n" not in str(err.value)


def test_a_record_that_does_not_fit_the_campus_is_refused(reference_campus) -> None:
    from multicas.validation import RecordRules

    bad = json.dumps({"schema": 1, "type": "feedback_record", **{**vars_of(record()), "action": "fly"}})
    with pytest.raises(TransportError):
        AgentReply.from_json(_reply(records=[bad]), RecordRules.for_campus(reference_campus))


def vars_of(r: FeedbackRecord) -> dict[str, object]:
    return {f: getattr(r, f) for f in r.__dataclass_fields__}


@pytest.mark.parametrize(
    "obs",
    [
        {},
        {"pose": [1, 2, 3]},
        {**step_observation(step_info(), 0.0, 1), "status": "maybe"},
        {**step_observation(step_info(), 0.0, 1), "signal": "shrug"},
        {**step_observation(step_info(), 0.0, 1), "action": "fly"},
        {**step_observation(step_info(), 0.0, 1), "step": -4},
        {**step_observation(step_info(), 0.0, 1), "waited": "no"},
        {**step_observation(step_info(), 0.0, 1), "reward": None},
        {**step_observation(step_info(), 0.0, 1), "features": {"a": 1}},
        {**step_observation(step_info(), 0.0, 1), "pose": [1, 2, 3, 4]},
    ],
)
def test_a_bad_step_observation_gives_a_transport_error(obs: dict[str, object]) -> None:
    with pytest.raises(TransportError):
        decode_step(obs, "step of robot_0")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_any_bytes_decode_or_give_a_transport_error(payload: bytes) -> None:
    for decode in (WorldMessage.from_json, AgentReply.from_json):
        with contextlib.suppress(TransportError):
            decode(payload)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["kind", "round", "robots", "live", "records", "actions", "starts",
                                        "baselines", "proc", "updates", "procs", "config", "run", "pose",
                                        "status", "action", "step", "reward"]), json_values))  # fmt: skip
def test_any_json_object_decodes_or_gives_a_transport_error(body: dict[str, object]) -> None:
    for kind, decode in (("world_step", WorldMessage.from_json), ("agent_reply", AgentReply.from_json)):
        with contextlib.suppress(TransportError):
            decode(json.dumps({"schema": 1, "type": kind, **body}))
    for observation in (decode_step, decode_reset):
        with contextlib.suppress(TransportError):
            observation(body, "obs")
