"""The fleet's profiles as the world sends them: exact relays, a total decoder, the feature sets followed."""

from __future__ import annotations

import base64
import contextlib
import copy
import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from service_helpers import json_values

from multicas.agent import CASAgent
from multicas.campus import Campus, load_campus
from multicas.domain import build_domain, complete_features
from multicas.errors import ConfigError, TransportError
from multicas.feedback import FeedbackRecord
from multicas.fleet import FleetCompetence, RelayedFleet
from multicas.profiles import make_profile_factory
from multicas.runtime.fleet_wire import FleetSender, check_tables, decode_tables, encode_table
from multicas.types import ACTION_INDEX


@pytest.fixture(scope="module")
def small() -> Campus:
    return load_campus("small")


def records(campus: Campus, n: int, seed: int = 0) -> list[FeedbackRecord]:
    """Answers at every obstacle kind, in contexts drawn from the complete model (time of day included)."""
    rng = np.random.default_rng(seed)
    complete = build_domain(campus, complete_features(campus))
    out = []
    for step in range(n):
        action = ("open", "cross")[step % 2]
        states = np.flatnonzero(complete.obstacle_action == ACTION_INDEX[action])
        features = complete.features(int(rng.choice(states)))
        out.append(
            FeedbackRecord(
                record_id=FeedbackRecord.new_id("fw", f"robot_{step % 3}", 0, step),
                robot=f"robot_{step % 3}",
                operator=("op_paper", "op_cautious")[int(rng.integers(2))],
                episode=0,
                step=step,
                action=action,
                level=int(rng.integers(1, 3)),
                signal=str(rng.choice(["approve", "disapprove"])),
                features=features,
                run="fw",
            )
        )
    return out


def robot(campus: Campus, fleet: object, active: dict[str, tuple[str, ...]] | None = None) -> CASAgent:
    agent = CASAgent("robot_0", 0, campus, profile_factory=lambda: None, rng=np.random.default_rng(0), fleet=fleet)  # type: ignore[arg-type]
    if active is not None:
        agent.set_active_features(active, 1)
    return agent


def sender(campus: Campus, profile: str = "counts", operator_model: str = "mixture") -> FleetSender:
    factory = make_profile_factory(profile, 7, search=True, operator_model=operator_model)
    complete = build_domain(campus, complete_features(campus))
    return FleetSender(FleetCompetence(campus, factory), campus, complete, ["robot_0", "robot_1"])


RELAYED = [("counts", "mixture"), ("counts", "pooled"), ("counts", "per-operator"), ("ga2m", "mixture")]


@pytest.mark.parametrize(("profile", "model"), RELAYED)
def test_a_robot_on_relayed_tables_believes_exactly_what_it_would_on_the_fitted_fleet(small, profile, model) -> None:
    """The same floats: a run of agent processes must write the in-process metrics."""
    world = sender(small, profile, model)
    world.add(records(small, 80))
    wider = {**small.active, "door": (*small.active["door"], "size"), "global": ("time_of_day",)}
    for active in (None, wider):
        relay = RelayedFleet()
        if active is not None:
            world.follow("robot_0", {k: tuple(v) for k, v in wider.items()}, 1)
        tables = decode_tables(check_tables(list(world.at_end()), "fleet"), small, "fleet")
        assert len(tables) == (2 if active is None else 4)  # per obstacle action, the sets of robot_0 and robot_1
        assert relay.install(tables) == len(tables)
        assert relay.install(tables) == 0  # the same versions again: nothing new
        relayed, fitted = robot(small, relay, active), robot(small, world.fleet, active)
        assert relayed.refit() is (active is None)  # a feature update refits already
        fitted.refit()
        for name in ("mean", "lower", "upper", "answers", "hopeful"):
            np.testing.assert_array_equal(getattr(relayed.belief, name), getattr(fitted.belief, name), err_msg=name)
        np.testing.assert_array_equal(relayed.feedback, fitted.feedback)


def test_the_sender_follows_updates_as_agents_take_them_and_sends_each_new_feature_set_once(small) -> None:
    world = sender(small)
    assert world.at_end() == ()  # no answer yet: no table
    world.add(records(small, 20))
    ends = world.at_end()
    assert [t["action"] for t in ends] == ["open", "cross"]
    assert world.at_start() == ()  # nothing changed since the end of the episode
    door = (*small.active["door"], "size")
    world.follow("robot_1", {**small.active, "door": door}, 2)
    world.follow("robot_1", {**small.active, "door": (*door, "color")}, 2)  # not newer: ignored, as the agent does
    world.follow("robot_0", {**small.active, "door": ("no such feature",)}, 3)  # refused by the agent too
    new = world.at_start()
    assert [(t["action"], tuple(t["features"])) for t in new] == [("open", ("region", "size", "state"))]  # campus order
    assert world.at_start() == ()
    assert len(world.at_end()) == 3  # robot_0's two sets and robot_1's new door set
    assert world.at_end()[0] is ends[0]  # no new record: the same version, encoded once


def test_a_relayed_profile_cannot_be_fitted_and_names_a_context_it_does_not_hold(small) -> None:
    world = sender(small)
    world.add(records(small, 20))
    table = decode_tables(list(world.at_end()), small, "fleet")[0]
    profile = table.fitted().profile
    with pytest.raises(ConfigError, match="fitted by the world"):
        profile.fit(None, ())  # type: ignore[arg-type]
    missing = table.contexts.max(axis=0, keepdims=True) + 0
    missing[0, 0] = len(small.features["door"][table.features[0]])  # one past the last value
    with pytest.raises(ConfigError, match="lacks a context"):
        profile.predict_yes(missing, np.array([1]))


@functools.cache
def _sample() -> dict[str, object]:
    """A valid table of the small campus (fitted once for every test that breaks a copy of it)."""
    campus = load_campus("small")
    world = sender(campus)
    world.add(records(campus, 20))
    return world.at_end()[0]


def _valid() -> dict[str, object]:
    return copy.deepcopy(_sample())


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"action": "fly"}, "action must be one of"),
        ({"features": ["region", "region"]}, "appears twice"),
        ({"features": ["warp"]}, "not a door feature"),
        ({"cardinality": [99]}, "cardinality must be"),
        ({"n": -1}, "n must be an integer"),
        ({"contexts": "not base64!"}, "contexts is not base64"),
        ({"contexts": "AAAA"}, "contexts holds 3 bytes"),
        ({"prior": 0.0}, "prior must be a positive number"),
        ({"prior": 2}, "prior must be a positive number"),
        ({"version": True}, "version must be an integer"),
    ],
)
def test_a_bad_table_is_refused_with_one_line_naming_what(small, change, reason) -> None:
    table = {**_valid(), **change}
    with pytest.raises(TransportError, match=reason) as err:
        decode_tables([table], small, "end: fleet")
    assert "\n" not in str(err.value)
    assert str(err.value).startswith("end: fleet[0]")


def _with_array(table: dict[str, object], name: str, dtype: str, edit) -> dict[str, object]:
    array = np.frombuffer(base64.b64decode(str(table[name])), dtype=dtype).copy()
    edit(array)
    return {**table, name: base64.b64encode(array.tobytes()).decode("ascii")}


@pytest.mark.parametrize(
    ("name", "dtype", "edit", "reason"),
    [
        ("yes", "<f8", lambda a: a.__setitem__(0, 1.5), "probabilities"),
        ("yes", "<f8", lambda a: a.__setitem__(0, np.nan), "probabilities"),
        ("contexts", "<i2", lambda a: a.__setitem__(0, 999), "code out of range"),
        ("contexts", "<i2", lambda a: a.__setitem__(0, -1), "code out of range"),
        ("keys", "<i8", lambda a: a.__setitem__(slice(None), a[::-1].copy()), "increasing"),
        ("stats", "<f8", lambda a: a.__setitem__(1, a[0] + 5), "answer counts"),
        ("stats", "<f8", lambda a: a.__setitem__(0, np.inf), "answer counts"),
    ],
)
def test_a_table_whose_arrays_are_out_of_range_is_refused(small, name, dtype, edit, reason) -> None:
    table = _valid()
    if name == "keys" and int(table["k"]) < 2:  # type: ignore[call-overload]
        pytest.fail("the sample table should count at least two contexts")
    with pytest.raises(TransportError, match=reason):
        decode_tables([_with_array(table, name, dtype, edit)], small, "fleet")


def test_a_duplicate_context_is_refused(small) -> None:
    table = _valid()
    width = len(table["features"])  # type: ignore[arg-type]
    bad = _with_array(table, "contexts", "<i2", lambda a: a.__setitem__(slice(width, 2 * width), a[:width].copy()))
    with pytest.raises(TransportError, match="appears twice"):
        decode_tables([bad], small, "fleet")


def test_a_round_trip_keeps_every_number(small) -> None:
    world = sender(small)
    world.add(records(small, 40))
    for sent in world.at_end():
        table = world.fleet.table(str(sent["action"]), tuple(sent["features"]), world.complete)  # type: ignore[arg-type]
        assert table is not None
        back = decode_tables([sent], small, "fleet")[0]
        np.testing.assert_array_equal(back.contexts, table.contexts)
        np.testing.assert_array_equal(back.yes, table.yes)
        for ours, theirs in zip(back.counts.parts(), table.counts.parts(), strict=True):
            np.testing.assert_array_equal(ours, theirs)
        assert (back.version, back.rows, back.features) == (table.version, table.rows, table.features)
    assert encode_table(decode_tables([sent], small, "fleet")[0]) == sent


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["action", "features", "version", "rows", "contexts", "n", "yes", "prior",
                                        "keys", "k", "stats", "cardinality"]), json_values))  # fmt: skip
def test_any_table_decodes_or_gives_a_transport_error(body: dict[str, object]) -> None:
    campus = load_campus("small")
    for value in (body, {**_sample(), **body}):
        with contextlib.suppress(TransportError):
            decode_tables(check_tables([value], "fleet"), campus, "fleet")
    with contextlib.suppress(TransportError):
        check_tables(body, "fleet")
