"""The world/agent messages: round trips, and total decoders (any bytes decode or give a TransportError)."""

from __future__ import annotations

import base64
import contextlib
import json
import zlib
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from service_helpers import json_values

from multicas.competence import PlanPolicy
from multicas.errors import ConfigError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.runtime import world_messages
from multicas.runtime.evaluation import PlanReport
from multicas.runtime.observations import decode_reset, decode_step, reset_observation, step_observation
from multicas.runtime.plan_wire import decode_report, encode_policy
from multicas.runtime.world_messages import MAX_MESSAGE_BYTES, AgentReply, WorldMessage
from multicas.types import AnswerStatus, Signal

#: A fleet table as the message layer sees it (a JSON object; its contents are the agent's to check).
TABLE = {"action": "open", "features": ["region", "state"], "version": 3}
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
        fleet=(TABLE,),
        updates={"robot_0": {"active": {"door": ["region", "state"]}, "version": 2}},
    )
    back = WorldMessage.from_json(message.to_json())
    assert back.kind == "step"
    assert back.round == 12
    assert back.live == ("robot_1",)
    assert back.fleet == (TABLE,)  # checked against the campus by the agent process (test_runtime_fleet_wire)
    info, reward = decode_step(back.robots["robot_0"], "step of robot_0")
    assert reward == -1.5
    assert info["pose"] == (2, 3, 1, "closed")
    assert info["status"] is AnswerStatus.OK
    assert info["signal"] is Signal.APPROVE
    assert info["executed"] == 17
    assert info["features"] == DOOR
    assert back.updates["robot_0"]["version"] == 2


def test_a_step_message_carries_its_round_and_observations_only_and_every_field_may_still_be_sent() -> None:
    """Fields at their default are left out (every agent process decodes a step message every step); a
    message that sends them all, as the world did before, decodes to the same message; a field that is
    there is checked as before."""
    message = WorldMessage(kind="step", round=12, robots={"robot_0": step_observation(step_info(), -1.5, 17)},
                           live=("robot_0",))  # fmt: skip
    wire = json.loads(message.to_json())
    assert set(wire) == {"schema", "type", "kind", "round", "robots", "live"}
    full = {**wire, "fleet": [], "episode": 0, "trial": 0, "number": 0, "checkpoint": False, "run": "", "config": {},
            "procs": {}, "updates": {}}  # fmt: skip
    assert WorldMessage.from_json(json.dumps(full).encode()) == WorldMessage.from_json(message.to_json()) == message
    for field, bad in (("episode", "x"), ("checkpoint", 1), ("fleet", {}), ("procs", []), ("run", 3)):
        with pytest.raises(TransportError, match=f"field '{field}' has the wrong type"):
            WorldMessage.from_json(json.dumps({**wire, field: bad}).encode())
    reply = AgentReply(kind="act", proc="robot_0", round=12, actions={"robot_0": 5})
    assert set(json.loads(reply.to_json())) == {"schema", "type", "kind", "proc", "round", "actions"}
    assert AgentReply.from_json(reply.to_json()) == reply


def test_a_reset_observation_round_trips() -> None:
    obs = reset_observation((0, 1, -1, ""), {"time_of_day": "night"}, ("a", "b"), (4, 5))
    decoded = decode_reset(json.loads(json.dumps(obs)), "reset")
    assert decoded == {"pose": (0, 1, -1, ""), "globals": {"time_of_day": "night"}, "task": ("a", "b"), "goal": (4, 5)}


def policy(states: int = 5) -> PlanPolicy:
    action = np.arange(states) % 7
    return PlanPolicy({"door": ("region", "state"), "global": ()}, action, action % 4, np.where(action > 2, 1, -1))


def test_a_reply_round_trips_with_its_plans() -> None:
    report = PlanReport(
        policy(), 12.5, "door:region+state;crosswalk:region;global:", {(2, 6): policy(), (4, 1): policy()}
    )
    reply = AgentReply(kind="act", proc="robot_0", round=3, actions={"robot_0": 27, "robot_1": 0},
                       records=(record(),), starts={"robot_0": report})  # fmt: skip
    back = AgentReply.from_json(reply.to_json())
    assert back.actions == {"robot_0": 27, "robot_1": 0}
    assert back.records == (record(),)
    got = back.starts["robot_0"]
    assert (got.expected_cost, got.features) == (12.5, report.features)
    for sent, came in [(report.policy, got.policy), *((report.tasks[g], got.tasks[g]) for g in report.tasks)]:
        assert came.active == sent.active
        for name in ("action", "level", "obstacle_level"):
            np.testing.assert_array_equal(getattr(came, name), getattr(sent, name))
    assert got.tasks is not None
    assert sorted(got.tasks) == [(2, 6), (4, 1)]


def _plan(**changes: object) -> dict[str, object]:
    body = {**encode_policy(policy()), **changes}
    return {"policy": body, "expected_cost": 1.0, "features": "door:region", "tasks": None}


def _packed(values: list[int], level: int = 1) -> str:
    return base64.b64encode(zlib.compress(bytes(np.array(values, dtype=np.int8).tobytes()), level)).decode()


def _reply(**changes: object) -> bytes:
    body = {"schema": 1, "type": "agent_reply", "kind": "act", "proc": "robot_0", "round": 1, "robots": [],
            "actions": {}, "records": [], "starts": {}}  # fmt: skip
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
        (_reply(starts={"robot_0": {**_plan(), "expected_cost": "high"}}), "number"),
        (_reply(starts={"robot_0": []}), "object"),
        (_reply(starts={"robot_0": _plan(packed="not base64!")}), "base64"),
        (_reply(starts={"robot_0": _plan(states=6)}), "expected 18"),
        (_reply(starts={"robot_0": _plan(states=0)}), "states"),
        (_reply(starts={"robot_0": _plan(packed=_packed([0] * 14 + [9]), states=5)}), "out of range"),
        (_reply(starts={"robot_0": _plan(packed=_packed([7, 0, 0] + [0] * 12), states=5)}), "out of range"),
        (_reply(starts={"robot_0": _plan(packed=_packed([0] * 10**6, 9), states=5)}), "expected 15"),
        (_reply(starts={"robot_0": _plan(active={"door": "region"})}), "list"),
        (_reply(starts={"robot_0": {**_plan(), "tasks": [[1, 2]]}}), "row, col, plan"),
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


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["kind", "round", "robots", "live", "records", "fleet", "actions", "starts",
                                        "policy", "proc", "updates", "procs", "config", "run", "pose",
                                        "status", "action", "step", "reward"]), json_values))  # fmt: skip
def test_any_json_object_decodes_or_gives_a_transport_error(body: dict[str, object]) -> None:
    for kind, decode in (("world_step", WorldMessage.from_json), ("agent_reply", AgentReply.from_json)):
        with contextlib.suppress(TransportError):
            decode(json.dumps({"schema": 1, "type": kind, **body}))
    for observation in (decode_step, decode_reset):
        with contextlib.suppress(TransportError):
            observation(body, "obs")


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["policy", "expected_cost", "features", "tasks", "active", "states", "packed"]),
                       json_values))  # fmt: skip
def test_any_plan_report_decodes_or_gives_a_transport_error(body: dict[str, object]) -> None:
    for value in (body, {**_plan(), **body}, _plan(**body)):
        with contextlib.suppress(TransportError):
            decode_report(value, "starts.robot_0")


def test_each_process_gets_its_own_robots_part_and_the_fleet_tables() -> None:
    obs = reset_observation((0, 1, -1, ""), {"time_of_day": "night"}, ("a", "b"), (4, 5))
    message = WorldMessage(
        kind="step",
        round=4,
        robots={"robot_0": obs, "robot_1": obs, "robot_2": obs},
        live=("robot_0", "robot_2"),
        fleet=(TABLE,),
        updates={"robot_1": {"active": {}, "version": 3}},
    )
    payloads = message.encode_for({"p0": ["robot_0"], "p1": ["robot_1", "robot_2"]})
    mine = {proc: WorldMessage.from_json(payload) for proc, payload in payloads.items()}
    assert set(mine["p0"].robots) == {"robot_0"}
    assert set(mine["p1"].robots) == {"robot_1", "robot_2"}
    assert (mine["p0"].live, mine["p1"].live) == (("robot_0",), ("robot_2",))
    assert (dict(mine["p0"].updates), set(mine["p1"].updates)) == ({}, {"robot_1"})
    assert mine["p0"].fleet == mine["p1"].fleet == (TABLE,)
    assert all(m.round == 4 and m.kind == "step" for m in mine.values())
    quiet = WorldMessage(kind="step", round=5, robots={"robot_0": obs}, live=("robot_0",))
    assert set(quiet.encode_for({"p0": ["robot_0"], "p1": ["robot_1"]}, skip_empty=True)) == {"p0"}


def test_a_world_message_an_agent_would_refuse_is_refused_by_the_world_with_its_size() -> None:
    """Fleet tables too large for a message stop the world with one line, instead of agents dropping every end."""
    table = {**TABLE, "contexts": "A" * (MAX_MESSAGE_BYTES // 2)}
    with pytest.raises(ConfigError, match=r"would be \d+ bytes .*1 fleet tables") as err:
        WorldMessage(kind="end", round=3, fleet=(table,)).to_json()
    assert "\n" not in str(err.value)


def _mostly(valid: st.SearchStrategy, invalid: st.SearchStrategy) -> st.SearchStrategy:
    """``valid`` three times in four: bodies that the in-line decoders take, and ones they must give up on."""
    return st.sampled_from([True, True, True, False]).flatmap(lambda ok: valid if ok else invalid)


_IDS = _mostly(
    st.sampled_from(["robot_0", "robot_12", "op_paper"]), st.sampled_from(["robot/1", "", "@robot", "a b", "x" * 300])
)
_PLAIN = {
    "kind": _mostly(st.sampled_from(["step", "act"]), st.sampled_from(["reset", "end", "join"]) | st.integers()),
    "round": _mostly(st.integers(0, 9), st.sampled_from([-1, 2**31, True, 1.0, "1"])),
    "robots": _mostly(
        st.dictionaries(_IDS, _mostly(st.just({"pose": [1, 2, 3, ""]}), st.lists(st.integers())), max_size=3),
        st.lists(_IDS),
    ),
    "live": _mostly(st.lists(_IDS, max_size=3), st.lists(st.integers(), min_size=1) | st.text()),
    "proc": _mostly(_IDS, st.integers()),
    "actions": _mostly(
        st.dictionaries(_IDS, _mostly(st.integers(0, 27), st.sampled_from([-1, 28, True, 1.5])), max_size=3),
        st.lists(_IDS),
    ),
}


def _decoded(decode, payload: bytes) -> object:
    try:
        return decode(payload)
    except TransportError:
        return TransportError


#: Each message type with the fields of its usual shape required (so that the in-line path is taken often)
#: and every other field of either shape optional.
_SHAPES = {
    ("world_step", "step"): ("kind", "round", "robots", "live"),
    ("agent_reply", "act"): ("kind", "proc", "round", "actions"),
}


def _around(shape: tuple[str, str]) -> st.SearchStrategy[tuple[str, dict[str, object]]]:
    required = _SHAPES[shape]
    body = st.fixed_dictionaries(
        {k: _PLAIN[k] for k in required}, optional={k: v for k, v in _PLAIN.items() if k not in required}
    )
    return body.map(lambda b: (shape[0], b))


@settings(max_examples=600, deadline=None)
@given(st.one_of(*(_around(shape) for shape in _SHAPES)))
def test_the_in_line_step_and_act_decoders_give_what_the_full_decoders_give(case) -> None:
    """Bodies around the usual shapes of a step message and an act reply, with and without the in-line path."""
    kind, body = case
    decode = WorldMessage.from_json if kind == "world_step" else AgentReply.from_json
    payload = json.dumps({"schema": 1, "type": kind, **body}).encode()
    fast = _decoded(decode, payload)
    with (
        mock.patch.object(world_messages, "_plain_step", return_value=None),
        mock.patch.object(world_messages, "_plain_act", return_value=None),
    ):
        full = _decoded(decode, payload)
    assert fast == full


def test_the_usual_step_message_and_act_reply_take_the_in_line_path() -> None:
    """The shapes the world and the agents send every step are the ones the in-line decoders take."""
    step = WorldMessage(
        kind="step", round=4, robots={"robot_0": step_observation(step_info(), -1.0, 9)}, live=("robot_0",)
    )
    payload = step.encode_for({"robot_0": ("robot_0",)}, skip_empty=True)["robot_0"]
    assert world_messages._plain_step(json.loads(payload)) == WorldMessage.from_json(payload) == step
    reply = AgentReply(kind="act", proc="robot_0", round=4, actions={"robot_0": 9})
    assert world_messages._plain_act(json.loads(reply.to_json())) == AgentReply.from_json(reply.to_json()) == reply
